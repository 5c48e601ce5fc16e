"""jaxhand.render: headless rendering and the applications built on it.

The moderngl (EGL) `Renderer` (RGB, metric depth, masks, overlays), animation writers, the
paper's demo (`jaxhand demo`), the command line and the browser pose editor (`jaxhand.render.gui`).
Cameras and the differentiable soft silhouette are pure JAX and live in the core
(`jaxhand.Camera`, `jaxhand.soft_silhouette`).

Names load on first use (`lazy_loader`, as in `jaxhand`): the command line imports this package
without loading NumPy, JAX or moderngl. The public names are listed in ``__init__.pyi``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)
