"""One range scan as a laser range-finder gives it: a grid of 3-D points, a validity mask and
an intensity channel, with `.npz` save/load and PLY export (see `jaxhand.scan` for the frames)."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import equinox as eqx
import numpy as np
from jaxtyping import Bool, Float

from jaxhand.files import atomic_path

__all__ = ["RangeScan"]

_REQUIRED_FIELDS = ("points", "mask", "intensity")


class RangeScan(eqx.Module):
    """One range scan: a grid of 3-D points seen from above, as a laser range-finder gives it.

    **Fields:**

    - `points`: (H, W, 3) float64, the 3-D point of every pixel in the scanner frame [m]
      (x along the columns, y along the rows, z up; platform top at z = 0). Invalid pixels
      hold zeros.
    - `mask`: (H, W) bool, True where the scanner got a return.
    - `intensity`: (H, W) float64, returned intensity in [0, 1] (diffuse surfaces give
      albedo x cos(incidence); the retro-reflective markers give 1).
    - `scanner_from_object`: (4, 4) float64, ground truth: the placement of the replica's object
      frame in this scan's frame (identity when unknown, e.g. a real scan). The processing
      (`merge_scans`) never reads it.
    - `side`: static, `"palm"`, `"back"` or `"unknown"`.
    """

    points: Float[np.ndarray, "H W 3"]
    mask: Bool[np.ndarray, "H W"]
    intensity: Float[np.ndarray, "H W"]
    scanner_from_object: Float[np.ndarray, "4 4"]
    side: str = eqx.field(static=True, default="unknown")

    def __init__(self, points, mask, intensity, scanner_from_object=None, side="unknown"):
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"RangeScan: `points` must have shape (H, W, 3), got {points.shape}")
        h, w = points.shape[:2]
        mask = np.asarray(mask)
        if mask.dtype != np.bool_ and not (mask.dtype.kind in "iuf" and np.all((mask == 0) | (mask == 1))):
            raise ValueError("RangeScan: `mask` must be boolean (or 0/1), True where the scanner got a return")
        mask = mask.astype(bool)
        intensity = np.asarray(intensity, dtype=np.float64)
        if mask.shape != (h, w):
            raise ValueError(f"RangeScan: `mask` must have shape {(h, w)}, got {mask.shape}")
        if intensity.shape != (h, w):
            raise ValueError(f"RangeScan: `intensity` must have shape {(h, w)}, got {intensity.shape}")
        if not np.all(np.isfinite(intensity[mask])):
            raise ValueError("RangeScan: `intensity` must be finite where `mask` is True")
        if scanner_from_object is None:
            scanner_from_object = np.eye(4)
        scanner_from_object = np.asarray(scanner_from_object, dtype=np.float64)
        if scanner_from_object.shape != (4, 4):
            raise ValueError(
                f"RangeScan: `scanner_from_object` must have shape (4, 4), got {scanner_from_object.shape}"
            )
        if side not in ("palm", "back", "unknown"):
            raise ValueError(f"RangeScan: `side` must be 'palm', 'back' or 'unknown', got {side!r}")
        self.points = points
        self.mask = mask
        self.intensity = intensity
        self.scanner_from_object = scanner_from_object
        self.side = side

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W), the grid size."""
        return self.mask.shape

    def valid_points(self) -> Float[np.ndarray, "N 3"]:
        """(N, 3) the points of the valid pixels, row-major order [m, scanner frame]."""
        return self.points[self.mask]

    def save(self, path: str | os.PathLike) -> Path:
        """Write the scan to `path` (`.npz`, compressed), atomically (temporary name, rename).

        **Returns:** the path written.
        """
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(
                f,
                points=self.points,
                mask=self.mask,
                intensity=self.intensity,
                scanner_from_object=self.scanner_from_object,
                side=np.array(self.side),
            )
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> RangeScan:
        """Read a scan written by `save`.

        Raises `ValueError` naming the file when it is not an ``.npz`` archive of arrays (a
        ``.npy`` file, pickled objects, anything else), or naming the field when a required field
        (`points`, `mask`, `intensity`) is missing; `scanner_from_object` and `side` are optional.
        """
        try:
            data = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise ValueError(f"RangeScan.load: {os.fspath(path)!r} is not a scan written by RangeScan.save ({err})") from err
        if not isinstance(data, np.lib.npyio.NpzFile):  # a .npy file: one bare array
            raise ValueError(f"RangeScan.load: {os.fspath(path)!r} is a single array, not a scan written by RangeScan.save")
        with data:
            missing = [k for k in _REQUIRED_FIELDS if k not in data.files]
            if missing:
                raise ValueError(
                    f"RangeScan.load: {os.fspath(path)!r} lacks the field(s) {', '.join(missing)} "
                    f"(expected {', '.join(_REQUIRED_FIELDS)})"
                )
            try:
                sfo = data["scanner_from_object"] if "scanner_from_object" in data.files else None
                side = str(data["side"]) if "side" in data.files else "unknown"
                fields = data["points"], data["mask"], data["intensity"]
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:  # an object array, a damaged member
                raise ValueError(f"RangeScan.load: {os.fspath(path)!r} is not a scan written by RangeScan.save ({err})") from err
            return cls(*fields, sfo, side)

    def to_ply(self, path: str | os.PathLike, *, only_valid: bool = True) -> Path:
        """Export the valid points as a PLY point cloud (through trimesh), grey levels from the
        intensity; written atomically. **Returns:** the path written."""
        import trimesh

        path = Path(path)
        pts = self.points[self.mask] if only_valid else self.points.reshape(-1, 3)
        inten = self.intensity[self.mask] if only_valid else self.intensity.reshape(-1)
        grey = np.clip(np.round(inten * 255.0), 0, 255).astype(np.uint8)
        colors = np.stack([grey, grey, grey, np.full_like(grey, 255)], axis=-1)
        cloud = trimesh.PointCloud(pts, colors=colors)
        data = cloud.export(file_type="ply")
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            f.write(data)
        return path
