"""The public names of `jaxhand.render` and the modules they come from (loaded on first use by
`lazy_loader.attach_stub` in ``__init__.py``; type checkers read this file)."""

from . import animation as animation
from . import context as context
from . import demo as demo
from . import mesh as mesh
from . import rasterizer as rasterizer
from . import shaders as shaders
from .animation import write_gif as write_gif
from .animation import write_mp4 as write_mp4
from .animation import write_png as write_png
from .context import EGLUnavailableError as EGLUnavailableError
from .rasterizer import EmptyViewWarning as EmptyViewWarning
from .rasterizer import Renderer as Renderer
from .rasterizer import RenderResult as RenderResult
