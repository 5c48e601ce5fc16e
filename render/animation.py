"""Still images and animations: PNG, GIF and MP4 writers (imageio, imageio-ffmpeg).

Every writer encodes into a temporary file in the destination folder and renames it onto the
final name only once encoding succeeded, so a crash or an interrupt never leaves a truncated
file under the final name. A destination that cannot be written raises ``OSError`` (a
``PermissionError`` or ``FileNotFoundError`` subclass where applicable) naming the path,
before any encoding work is done.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from jaxhand.files import atomic_path

__all__ = ["write_png", "write_gif", "write_mp4"]


def _as_frame(image, name: str = "image") -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 2:
        pass
    elif a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"{name} must have shape (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name} must be non-empty, got shape {a.shape}")
    if a.dtype == np.uint8:
        return a
    if a.dtype == np.bool_:
        return a.astype(np.uint8) * 255
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or inf")
        return (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    raise ValueError(f"{name} must be uint8, bool or float in [0, 1], got dtype {a.dtype}")


def _check_destination(path) -> Path:
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise IsADirectoryError(f"cannot write {str(path)!r}: it is a directory")
    if parent.exists() and not parent.is_dir():
        raise NotADirectoryError(f"cannot write {str(path)!r}: {str(parent)!r} is a file, not a folder")
    if not parent.is_dir():
        raise FileNotFoundError(f"cannot write {str(path)!r}: the folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"cannot write {str(path)!r}: the folder {str(parent)!r} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise PermissionError(f"cannot write {str(path)!r}: the file exists and is read-only")
    return path


@contextlib.contextmanager
def _closing(writer) -> Iterator[None]:
    # imageio's writers do not close (flush) when the body raises; close them ourselves so that
    # no encoder finishes a file after we removed it
    try:
        yield
    except BaseException:
        with contextlib.suppress(Exception):  # keep the original error
            writer.close()
        raise
    writer.close()


def _progress(frames, progress: bool, desc: str, total: int | None):
    if not progress:
        return frames
    from tqdm.auto import tqdm

    return tqdm(frames, desc=desc, total=total, unit="frame")


def write_png(path: str | os.PathLike, image) -> Path:
    """Write one image as PNG, atomically.

    **Arguments:**

    - ``path``: destination file.
    - ``image``: (H, W), (H, W, 3) or (H, W, 4); uint8, bool, or float in [0, 1].

    **Returns:** the path written.
    """
    import imageio.v3 as iio

    frame = _as_frame(image)
    path = _check_destination(path)
    with atomic_path(path, ".png") as tmp:
        iio.imwrite(tmp, frame, extension=".png")
    return path


def _frames_list(frames) -> tuple[Iterable, int | None]:
    if isinstance(frames, np.ndarray):
        if frames.ndim not in (3, 4):
            raise ValueError(f"frames must have shape (N, H, W) or (N, H, W, C), got {frames.shape}")
        if frames.shape[0] == 0:
            raise ValueError("frames must contain at least one frame")
        return frames, frames.shape[0]
    try:
        total = len(frames)  # type: ignore[arg-type]
    except TypeError:
        total = None
    if total == 0:
        raise ValueError("frames must contain at least one frame")
    return frames, total


def write_gif(
    path: str | os.PathLike, frames, *, fps: float = 10.0, loop: int = 0, progress: bool = False
) -> Path:
    """Write frames as an animated GIF, atomically.

    **Arguments:**

    - ``path``: destination file.
    - ``frames``: (N, H, W[, 3]) array or an iterable of images of one size (as in
      :func:`write_png`).
    - ``fps``: frames per second (> 0); ``loop``: 0 loops forever.
    - ``progress``: show a tqdm progress bar.

    **Returns:** the path written.
    """
    import imageio.v2 as iio2

    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"fps must be positive, got {fps}")
    frames, total = _frames_list(frames)
    path = _check_destination(path)
    with atomic_path(path, ".gif") as tmp:
        n = 0
        shape = None
        writer = iio2.get_writer(tmp, format="GIF", mode="I", duration=1000.0 / fps, loop=loop)
        with _closing(writer):
            for i, im in enumerate(_progress(frames, progress, f"GIF {path.name}", total)):
                frame = _as_frame(im, f"frames[{i}]")
                if shape is None:
                    shape = frame.shape
                elif frame.shape != shape:
                    raise ValueError(f"frames[{i}] has shape {frame.shape}, expected {shape} like frames[0]")
                writer.append_data(frame)
                n += 1
        if n == 0:
            raise ValueError("frames must contain at least one frame")
    return path


def write_mp4(
    path: str | os.PathLike,
    frames,
    *,
    fps: float = 30.0,
    quality: float = 8.0,
    progress: bool = False,
) -> Path:
    """Write frames as an H.264 MP4 (imageio-ffmpeg), atomically.

    Frame sizes are padded by ffmpeg to multiples of 16 where needed (``macro_block_size``).

    **Arguments:**

    - ``path``: destination file.
    - ``frames``: (N, H, W[, 3]) array or an iterable of images of one size.
    - ``fps``: frames per second (> 0); ``quality``: 0..10 (imageio's scale, higher is better).
    - ``progress``: show a tqdm progress bar.

    **Returns:** the path written.
    """
    import imageio.v2 as iio2

    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"fps must be positive, got {fps}")
    if not (0 <= quality <= 10):
        raise ValueError(f"quality must be in [0, 10], got {quality}")
    frames, total = _frames_list(frames)
    path = _check_destination(path)
    with atomic_path(path, ".mp4") as tmp, warnings.catch_warnings():
        # ffmpeg runs as a subprocess (fork + exec at once); JAX's fork warning does not apply
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        n = 0
        shape = None
        writer = iio2.get_writer(
            tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=quality, pixelformat="yuv420p"
        )
        with _closing(writer):
            for i, im in enumerate(_progress(frames, progress, f"MP4 {path.name}", total)):
                frame = _as_frame(im, f"frames[{i}]")
                if frame.ndim == 2:
                    frame = np.repeat(frame[..., None], 3, axis=-1)
                elif frame.shape[-1] == 4:
                    frame = frame[..., :3]
                if shape is None:
                    shape = frame.shape
                elif frame.shape != shape:
                    raise ValueError(f"frames[{i}] has shape {frame.shape}, expected {shape} like frames[0]")
                writer.append_data(np.ascontiguousarray(frame))
                n += 1
        if n == 0:
            raise ValueError("frames must contain at least one frame")
    return path
