"""Hand masks from a segmentation model, for the silhouette term of a fit (the ``detect`` extra).

`segment_hands(images, landmarks)` cuts a square about each image's landmarks (`hand_box`),
runs MediaPipe's selfie segmentation (Apache-2.0; its model ships in the same wheel as MediaPipe
Hands, so nothing is downloaded) on it at the model's 256 px input and reduces the mask to
`MASK_SIZE` px. The model segments people: on a hand close up, the hand and whatever of the arm
is in the square, so fit its masks with the forearm cut (`forearm_cut`). `HandMasks.camera`
gives each mask's camera (`Camera.crop` of the images'), `HandMasks.observation` the whole
`SilhouetteObs`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from jaxhand._numbers import is_integer, is_real_number
from jaxhand.camera import Camera, crop_image

from .forearm import forearm_cut
from .observations import SilhouetteObs

__all__ = ["HandMasks", "hand_box", "segment_hands"]

MASK_SIZE = 128
"""[px] The masks' side: the silhouette stage's resolution (`jaxhand.fitting.pose_fit`)."""
SEGMENT_SIZE = 256
"""[px] The selfie segmentation model's input (its general model)."""
CROP_MARGIN = 0.8
"""Half the crop's side, in units of the landmarks' larger extent (width or height)."""


def hand_box(pixels, margin: float = CROP_MARGIN) -> tuple[float, float, float, float]:
    """``(x0, y0, side, side)`` [px]: the square about the landmarks `pixels` (L, 2) (NaN where
    unseen), centred on their bounding box, of side ``2 · margin`` times its larger extent."""
    if not is_real_number(margin) or not (math.isfinite(margin) and margin > 0):
        raise ValueError(f"margin: expected a finite number > 0 (the landmarks' extents), got {margin!r}")
    px = np.asarray(pixels, np.float64)
    seen = px[np.all(np.isfinite(px), axis=-1)] if px.ndim == 2 else px[:0]
    if px.ndim != 2 or px.shape[-1] != 2 or len(seen) < 2:
        raise ValueError(f"pixels: expected (L, 2) landmarks [px] with at least two seen, got shape {px.shape}")
    lo, hi = seen.min(0), seen.max(0)
    half = margin * float(np.max(hi - lo))
    if not half > 0:
        raise ValueError("pixels: the landmarks coincide; no box about them")
    return (float((lo[0] + hi[0]) / 2 - half), float((lo[1] + hi[1]) / 2 - half), 2 * half, 2 * half)


@dataclass(frozen=True)
class HandMasks:
    """`segment_hands`' masks of N images (NumPy arrays).

    **Fields:** `masks` (N, S, S) bool (S = `MASK_SIZE`; all False where no landmarks);
    `boxes` (N, 4) ``(x0, y0, side, side)`` [px of the images] of each crop (NaN where none);
    `found` (N,) bool, the image had landmarks.
    """

    masks: np.ndarray
    boxes: np.ndarray
    found: np.ndarray

    def __len__(self) -> int:
        return int(self.found.shape[0])

    def camera(self, k: int, camera: Camera) -> Camera:
        """The camera of image `k`'s mask: `camera` (the images') cropped to its box."""
        if not is_integer(k) or not -len(self) <= k < len(self):
            raise ValueError(f"k: expected the index of one of the {len(self)} images, got {k!r}")
        if not self.found[k]:
            raise ValueError(f"k: image {k} has no mask (no landmarks there)")
        size = self.masks.shape[-2:]
        return camera.crop(*(float(b) for b in self.boxes[k]), size=(int(size[0]), int(size[1])))

    def observation(self, k: int, camera: Camera, pixels=None, *, convention: str = "mediapipe21", **options) -> SilhouetteObs:
        """Image `k`'s `SilhouetteObs` (one view): its mask and camera, with the pixels past
        the wrist left out when its landmarks `pixels` (L, 2) [px of `camera`] are given
        (`forearm_cut`); `options` go to `SilhouetteObs` (weight, edge_sigma, edge_offset)."""
        crop = self.camera(k, camera)
        valid = None if pixels is None else forearm_cut(pixels, camera, crop, convention=convention)
        return SilhouetteObs(self.masks[k][None], crop, valid=valid, **options)


def segment_hands(images: Iterable | np.ndarray, pixels, *, fill: float | None = None, progress: bool = False) -> HandMasks:
    """Masks of the hand in each image: MediaPipe's selfie segmentation on a square about its
    landmarks (see the module docstring).

    **Arguments:**

    - `images`: RGB images, an array (N, H, W, 3) or an iterable of (H, W, 3) arrays (uint8
      0..255 or floats in [0, 1]), those the landmarks were found in.
    - `pixels`: (N, L, 2) landmarks [px] (e.g. `Landmarks.pixels`); an image whose landmarks are
      all NaN gets no mask.
    - `fill`: the value (0..255) of the crop's pixels past the image's edge; default the median
      of the image's own border (its background, as near as one number gets).
    - `progress`: show a tqdm progress bar.

    **Returns:** a `HandMasks`.

    **Raises:** `ImportError` naming the ``detect`` extra when MediaPipe is not installed;
    `ValueError` for images and landmarks of different counts or a bad image.
    """
    from .landmark_detection import as_rgb_image, check_not_a_path

    check_not_a_path(images)
    if fill is not None and (
        not is_real_number(fill) or not 0 <= fill <= 255
    ):
        raise ValueError(f"fill: expected None or a value in [0, 255], got {fill!r}")  # NaN fails too
    try:
        from mediapipe.python.solutions.selfie_segmentation import SelfieSegmentation
    except ImportError as err:
        raise ImportError("segment_hands needs MediaPipe: pip install 'jaxhand[detect]'") from err

    px = np.asarray(pixels, np.float64)
    if px.ndim != 3 or px.shape[-1] != 2:
        raise ValueError(f"pixels: expected (N, L, 2) landmarks [px], got shape {px.shape}")
    n = px.shape[0]
    masks = np.zeros((n, MASK_SIZE, MASK_SIZE), bool)
    boxes = np.full((n, 4), np.nan)
    found = np.zeros(n, bool)
    count = 0
    items = images if not progress else _progress(images, n)
    with SelfieSegmentation(model_selection=0) as seg:
        for k, image in enumerate(items):
            if k >= n:
                raise ValueError(f"images: more images than landmarks ({n})")
            count = k + 1
            img = as_rgb_image(image, k)
            if np.sum(np.all(np.isfinite(px[k]), axis=-1)) < 2:
                continue
            box = hand_box(px[k])
            pad = _border_median(img) if fill is None else float(fill)
            crop = np.clip(np.rint(crop_image(img, *box, size=(SEGMENT_SIZE, SEGMENT_SIZE), fill=pad)), 0, 255).astype(np.uint8)
            prob = seg.process(crop).segmentation_mask
            masks[k] = crop_image(prob, 0.0, 0.0, SEGMENT_SIZE, SEGMENT_SIZE, size=(MASK_SIZE, MASK_SIZE)) >= 0.5
            boxes[k], found[k] = box, True
    if count != n:
        raise ValueError(f"images: {count} images for {n} landmark sets")
    return HandMasks(masks, boxes, found)


def _border_median(image: np.ndarray) -> float:
    """The median value of an image's outermost rows and columns (all channels)."""
    return float(np.median(np.concatenate([image[0].ravel(), image[-1].ravel(), image[:, 0].ravel(), image[:, -1].ravel()])))


def _progress(images, n):
    from tqdm import tqdm

    return tqdm(images, total=n, desc="segmenting", unit="frame")
