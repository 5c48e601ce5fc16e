"""Headless rendering of jaxhand meshes: cameras, a moderngl (EGL) rasterizer, animations."""

from .camera import Camera as Camera
from .camera import camera_from_world as camera_from_world
from .camera import default_views as default_views
from .camera import look_at as look_at
from .camera import opengl_projection as opengl_projection
from .camera import orbit as orbit
from .camera import project as project
from .rasterizer import MARKER_PALETTE as MARKER_PALETTE
from .rasterizer import SKIN as SKIN
from .rasterizer import EmptyViewWarning as EmptyViewWarning
from .rasterizer import Renderer as Renderer
from .rasterizer import RenderResult as RenderResult
from .rasterizer import bones_from_parents as bones_from_parents
from .rasterizer import vertex_normals as vertex_normals
from .animation import write_gif as write_gif
from .animation import write_mp4 as write_mp4
from .animation import write_png as write_png
from .soft_silhouette import soft_silhouette as soft_silhouette
from .soft_silhouette import dense_soft_silhouette as dense_soft_silhouette
from .soft_silhouette import silhouette_loss as silhouette_loss
from .soft_silhouette import silhouette_pairs_needed as silhouette_pairs_needed
