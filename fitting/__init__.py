"""jaxhand.fitting: the hand's energy and postures estimated from observations (optimistix).

- `estimate_coupling`: the paper's joint-pair lines (eq. 8) from captured angles;
- `fit_dynamics`, `fit_dynamics_batch`: K and W (and optionally A, c) end to end from postures;
- `fit_prior`, `calibrate_dynamics`: the energy as a posture prior, from postures alone or
  from published figures;
- `fit_pose`: a posture (and the hand's root and size) from partial angles, 2-D or 3-D keypoints
  of a named convention (MediaPipe, OpenPose, MANO, WebXR), or 1-4 silhouettes; many frames in
  one call;
- `keypoint_convention`, `calibrate_convention`: where a detector's landmarks sit on the model;
  `calibrate_spread`: how far beyond a fit's reported spread its errors run;
- `fit_dynamics_silhouettes`: K and W from silhouettes of driven motions;
- `flexion_cycles`, `sample_dynamics`, `sample_postures`: synthetic data with known truth.

Marker motion capture (the paper's section 2.4) lives in its own namespace,
`jaxhand.fitting.mocap`. This package uses the `jaxhand` core only, never `jaxhand.render`.
"""

from .coupling import CouplingEstimate as CouplingEstimate
from .coupling import estimate_coupling as estimate_coupling
from .coupling import plot_coupling as plot_coupling
from .fit import FitResult as FitResult
from .fit import fit_dynamics as fit_dynamics
from .fit import fit_dynamics_batch as fit_dynamics_batch
from .forearm import forearm_cut as forearm_cut
from .forearm import forearm_mesh as forearm_mesh
from .hand_segmentation import HandMasks as HandMasks
from .hand_segmentation import hand_box as hand_box
from .hand_segmentation import segment_hands as segment_hands
from .identifiability import Identifiability as Identifiability
from .keypoint_conventions import KeypointConvention as KeypointConvention
from .keypoint_conventions import convention_names as convention_names
from .keypoint_conventions import keypoint_convention as keypoint_convention
from .keypoint_conventions import load_convention as load_convention
from .keypoint_conventions import save_convention as save_convention
from .landmark_calibration import ConventionCalibration as ConventionCalibration
from .landmark_calibration import calibrate_convention as calibrate_convention
from .landmark_detection import LandmarkDetector as LandmarkDetector
from .landmark_detection import Landmarks as Landmarks
from .landmark_detection import detect_landmarks as detect_landmarks
from .observations import Keypoints2DObs as Keypoints2DObs
from .observations import Keypoints3DObs as Keypoints3DObs
from .observations import Observations as Observations
from .observations import SilhouetteObs as SilhouetteObs
from .pose_fit import PoseFit as PoseFit
from .pose_fit import fit_pose as fit_pose
from .posture_data import PostureData as PostureData
from .posture_data import predict_postures as predict_postures
from .prior_fit import Calibration as Calibration
from .prior_fit import CouplingReport as CouplingReport
from .prior_fit import PriorFit as PriorFit
from .prior_fit import calibrate_dynamics as calibrate_dynamics
from .prior_fit import candidate_pairs as candidate_pairs
from .prior_fit import fit_prior as fit_prior
from .silhouette_dynamics import SilhouetteDynamicsFit as SilhouetteDynamicsFit
from .silhouette_dynamics import SilhouetteMotions as SilhouetteMotions
from .silhouette_dynamics import fit_dynamics_silhouettes as fit_dynamics_silhouettes
from .spread_calibration import SpreadCalibration as SpreadCalibration
from .spread_calibration import calibrate_spread as calibrate_spread
from .synthetic import FlexionSession as FlexionSession
from .synthetic import flexion_cycles as flexion_cycles
from .synthetic import sample_dynamics as sample_dynamics
from .synthetic import sample_postures as sample_postures
from .track import Track as Track
from .track import track as track
from .track import track_landmarks as track_landmarks
from .track import video_camera as video_camera
from .track_dynamics import TrackDynamics as TrackDynamics
from .track_dynamics import fit_track_dynamics as fit_track_dynamics
