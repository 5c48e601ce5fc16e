"""Tests run in float64 (users run float32 too: the key paths have float32 cases with looser
tolerances); fixtures shared by several test modules."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="module")
def replica():
    """The WebXR hand mesh as the plaster replica the range scans see."""
    import trimesh

    from jaxhand.skeleton import default_data_path

    return trimesh.load(default_data_path("right.glb"), force="mesh", process=False)


@pytest.fixture(scope="session")
def model():
    """The pose editor's model of the default hand, compiled once for every gui test module
    (they importorskip websockets)."""
    from jaxhand.render.gui.model import EditorModel, load_default_hand

    return EditorModel(load_default_hand())


@pytest.fixture(scope="module")
def server(model):
    """A pose editor server on a free port, for one test module."""
    from jaxhand.render.gui.server import ServerThread

    with ServerThread(model, port=0) as srv:
        yield srv


# The longest test files first (their measured share of a default run, longest first): pytest-xdist
# hands files to its workers in collection order, so a long file collected last would run alone
# at the end while the other worker idles. Files not named keep their order, after these.
_LONGEST_FIRST = (
    "test_types.py",  # pyright: about 40 s of one core whenever the tree changed
    "test_compilation_cache.py",
    "test_pose_fit.py",
    "test_fit.py",
    "test_mocap.py",
    "test_silhouette.py",
    "test_shape_annotations.py",
    "test_gui_browser.py",
    "test_webxr.py",
    "test_silhouette_stages.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
