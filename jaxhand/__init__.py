"""jaxhand: a differentiable JAX model of the human hand (Yasumuro, Chen & Chihara 1999).

Skeleton and forward kinematics, spring/inner-force equilibrium ("natural posture"), posture
completion from partial angles, range-scan surfaces and linear-blend skinning: pure JAX
functions (jit, vmap, grad). See README.md for a tour.
"""

__version__ = "0.1.0"

from .skeleton import DOF_NAMES as DOF_NAMES
from .skeleton import FINGERS as FINGERS
from .skeleton import JOINT_NAMES as JOINT_NAMES
from .skeleton import KEYPOINT_NAMES as KEYPOINT_NAMES
from .skeleton import PARENTS as PARENTS
from .skeleton import TIP_NAMES as TIP_NAMES
from .skeleton import Skeleton as Skeleton
from .skeleton import default_skeleton as default_skeleton
from .skeleton import dof_index as dof_index
from .skeleton import dof_indices as dof_indices
from .kinematics import Kinematics as Kinematics
from .kinematics import forward_kinematics as forward_kinematics
from .kinematics import rest_transforms as rest_transforms
from .kinematics import skinning_transforms as skinning_transforms
from .dynamics import Dynamics as Dynamics
from .dynamics import default_dynamics as default_dynamics
from .dynamics import inner_energy as inner_energy
from .dynamics import inner_force as inner_force
from .dynamics import make_dynamics as make_dynamics
from .dynamics import total_energy as total_energy
from .limits import JointLimits as JointLimits
from .limits import default_limits as default_limits
from .equilibrium import complete_posture as complete_posture
from .equilibrium import direct_inputs as direct_inputs
from .equilibrium import known_angles as known_angles
from .equilibrium import natural_posture as natural_posture
from .experiment import paper_experiment as paper_experiment
from .surface import Surface as Surface
from .surface import vertex_normals as vertex_normals
from .skinning import skin as skin
from .hand import Hand as Hand
from .hand import cache_dir as cache_dir
from .hand import default_hand as default_hand
from .hand import export_mesh as export_mesh
from .gltf import load_gltf_hand as load_gltf_hand
from .gltf import read_gltf_skin as read_gltf_skin
from .scan import MergedScan as MergedScan
from .scan import RangeScan as RangeScan
from .scan import RigidTransform as RigidTransform
from .scan import find_markers as find_markers
from .scan import match_markers as match_markers
from .scan import merge_scans as merge_scans
from .scan import place_markers as place_markers
from .scan import remove_platform as remove_platform
from .scan import rigid_align as rigid_align
from .scan import scan_replica as scan_replica
from .scan import simulate_scan as simulate_scan
from .surface_build import SurfaceBuild as SurfaceBuild
from .surface_build import build_surface as build_surface
from .surface_build import surface_error as surface_error
from .surface_build import surface_from_scans as surface_from_scans
