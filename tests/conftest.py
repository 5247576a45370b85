import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def _own_methods_stay_in_their_test(monkeypatch: pytest.MonkeyPatch) -> None:
    """A method of one's own that a test imports (``catalogue.known``, which the report reads) is
    forgotten after it, so that another test of the same worker sees the built-in catalogue."""
    from safectrl.experiments import catalogue

    monkeypatch.setattr(catalogue, "_LATEST", dict(catalogue._LATEST))
    monkeypatch.setattr(catalogue, "_IMPORTED", dict(catalogue._IMPORTED))
