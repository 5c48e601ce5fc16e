"""Range data of a hand replica: a laser range-finder simulator and the paper's processing (§3.1).

The paper scanned a plaster replica of a hand with a laser range-finder on a linear motion
platform, once from the palm side and once from the back, 512x512 3-D points each; it removed
the platform with a height threshold and merged the two sets through nine markers attached to
the replica, by the least-squares rigid motion between the marker positions.

This subpackage reproduces that pipeline in NumPy (it is data preparation, not part of the
differentiable model):

- `RangeScan` (`jaxhand.scan.range_scan`): one scan, a grid of points in the scanner's frame, a validity mask and an
  intensity channel; `.npz` save/load and PLY export.
- `simulate_scan` (`jaxhand.scan.simulator`): the scanner. The replica (any `trimesh.Trimesh`) lies on the platform and is
  seen from above as a height field (orthographic vertical rays cast with `trimesh.ray`, the
  embree backend when installed). The platform (the plane z = 0 of the scanner frame) is in the
  data wherever the hand is not. For the back scan the replica is turned over (a half turn about
  its long axis) and put down again under a random, seeded rigid motion that the processing
  never reads.
- `place_markers`: nine small spheres attached on the replica's outline, so that both scans see
  them; they are retro-reflective and show up as bright spots in the intensity channel.
- The processing (`jaxhand.scan.registration`): `remove_platform`, `find_markers`, `match_markers`, `rigid_align`,
  `merge_scans`, and the convenience pipeline `scan_replica`.

**Frames.** The *object frame* is the replica mesh's own frame (for the default hand, the frame
of `jaxhand/data/right.glb`, the one the default skeleton lives in). The *scanner frame* of a
scan has x along the platform's motion (grid columns), y across it (grid rows) and z up toward
the scanner; the platform's top is z = 0. Each scan records the ground-truth placement
`scanner_from_object` (4x4) for tests and for settling the skeleton (the paper did that by
hand); `merge_scans` never reads it. All lengths are metres.

**Markers.** The paper's markers were stickers; a flat sticker on the side of the hand is not seen
the same way from above and from below, so our markers are spheres of radius 2 mm whose centres
sit on the replica's silhouette outline seen along the palm normal (on the 2-D convex hull of the
outline, pushed outward by half a radius), where nothing else can hide them from either side.
`find_markers` estimates each centre by a least-squares sphere fit to the marker's points (exact
for noise-free data) or, as in the paper, by the 3-D centroid of the region (`fit="centroid"`,
biased by the visible half of the sphere).
"""

from .range_scan import RangeScan as RangeScan
from .registration import MergedScan as MergedScan
from .registration import RigidTransform as RigidTransform
from .registration import find_markers as find_markers
from .registration import match_markers as match_markers
from .registration import merge_scans as merge_scans
from .registration import remove_platform as remove_platform
from .registration import rigid_align as rigid_align
from .simulator import place_markers as place_markers
from .simulator import principal_frame as principal_frame
from .simulator import scan_replica as scan_replica
from .simulator import simulate_scan as simulate_scan
