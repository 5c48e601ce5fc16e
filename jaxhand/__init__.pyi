"""The public names of `jaxhand` and the modules they come from (loaded on first use by
`lazy_loader.attach_stub` in ``__init__.py``; type checkers read this file)."""

__version__: str

from . import camera as camera
from . import compilation_cache as compilation_cache
from . import dynamics as dynamics
from . import equilibrium as equilibrium
from . import experiment as experiment
from . import files as files
from . import gltf as gltf
from . import hand as hand
from . import kinematics as kinematics
from . import limits as limits
from . import prior as prior
from . import scan as scan
from . import silhouette as silhouette
from . import skeleton as skeleton
from . import skinning as skinning
from . import surface as surface
from . import surface_build as surface_build
from . import surface_cache as surface_cache
from . import webxr as webxr
from .camera import Camera as Camera
from .camera import default_views as default_views
from .camera import project as project
from .dynamics import Dynamics as Dynamics
from .dynamics import default_dynamics as default_dynamics
from .dynamics import handset_dynamics as handset_dynamics
from .dynamics import make_dynamics as make_dynamics
from .equilibrium import complete_posture as complete_posture
from .equilibrium import direct_inputs as direct_inputs
from .equilibrium import known_angles as known_angles
from .equilibrium import natural_posture as natural_posture
from .hand import Hand as Hand
from .hand import default_hand as default_hand
from .hand import export_mesh as export_mesh
from .kinematics import forward_kinematics as forward_kinematics
from .limits import JointLimits as JointLimits
from .limits import default_limits as default_limits
from .prior import conditional_posture as conditional_posture
from .prior import log_prior as log_prior
from .prior import posture_covariance as posture_covariance
from .prior import sample_prior as sample_prior
from .silhouette import soft_silhouette as soft_silhouette
from .skeleton import DOF_NAMES as DOF_NAMES
from .skeleton import Skeleton as Skeleton
from .skeleton import default_skeleton as default_skeleton
from .skeleton import dof_index as dof_index
from .skeleton import fingertips_on_skin as fingertips_on_skin
from .skinning import skin as skin
from .webxr import from_webxr_joints as from_webxr_joints
from .webxr import to_webxr_joints as to_webxr_joints
