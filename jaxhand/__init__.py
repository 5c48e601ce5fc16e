"""jaxhand: a differentiable JAX model of the human hand (Yasumuro, Chen & Chihara 1999).

Skeleton and forward kinematics, the spring and inner-force equilibrium ("natural posture"),
posture completion from partial angles, skin surfaces, linear-blend skinning, pinhole cameras
and a differentiable soft silhouette: pure JAX functions (jit, vmap, grad). See README.md.

The top level holds the core API. Further parts live in their own namespaces:

- `jaxhand.skeleton`, `jaxhand.kinematics`, `jaxhand.dynamics`, ...: every module's full API;
- `jaxhand.scan` and `jaxhand.surface_build`: range scans of a replica and the surface rebuilt
  from them;
- `jaxhand.fitting`: estimation of the energy and of postures (optimistix);
- `jaxhand.render`: the moderngl rasterizer, animations, the demo, the command line and the
  pose editor (imported on request only; the core never needs a GL context).

Names load on first use (SPEC 1 lazy loading, `lazy_loader`): `import jaxhand` itself imports no
JAX, so the command line answers ``--help`` at once. The public names and their modules are
listed, explicitly re-exported, in ``__init__.pyi`` (which type checkers read too).
"""

import lazy_loader as _lazy

__version__ = "0.1.0"

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)
