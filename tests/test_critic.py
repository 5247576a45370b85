"""The constraint critic: real exploration, real Bellman training, its geometry scored against the
true constraint, and its CasADi export checked against torch (value and gradient)."""

from __future__ import annotations

import copy
import io
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

from safectrl import critic as C
from safectrl import tasks
from safectrl.errors import ConfigError, ModelError

torch.set_num_threads(1)
PLANAR = ["circumnavigation", "navigation"]


@pytest.fixture(scope="module")
def trained() -> dict[str, tuple[C.ConstraintCritic, C.TrainReport]]:
    """The planar tasks at the default budget (steps, config, seed 0): trained once per module."""
    return {task: C.train_for_task(task) for task in PLANAR}


@pytest.fixture(scope="module")
def small_data() -> C.Transitions:
    return C.explore("circumnavigation", 4000, seed=3)


def _torch_value_and_grad(critic: C.ConstraintCritic, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = torch.tensor(points, dtype=torch.float64, requires_grad=True)
    g = critic(x)
    (grad,) = torch.autograd.grad(g.sum(), x)
    return g.detach().numpy(), grad.numpy()


def _casadi_value_and_grad(fn: ca.Function, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g, dg = fn.map(len(points))(points.T)
    return np.asarray(g).ravel(), np.asarray(dg).T


def _random_critic(activation: str, hidden: tuple[int, ...], dim: int = 2, seed: int = 0) -> C.ConstraintCritic:
    """A critic with random, larger-than-initial weights (so every activation works in its nonlinear range)."""
    task = "circumnavigation" if dim == 2 else "debridement"
    critic = C.make_critic(task, C.CriticConfig(hidden=hidden, activation=activation, seed=seed))
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in critic.linears():
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=gen) * 1.5 / layer.in_features ** 0.5)
            layer.bias.copy_(torch.randn(layer.bias.shape, generator=gen) * 0.5)
    return critic


# ---------------------------------------------------------------------------------------------
# 1. transitions and training


def test_explore_records_real_transitions_and_violations_end_episodes() -> None:
    spec = tasks.load("navigation")
    data = C.explore(spec, 6000, seed=1)
    assert len(data) == 6000 and data.p.shape == (6000, 2) and data.a.shape == (6000, 2)
    h_next = spec.constraint_set().signed_distance(data.p_next)
    np.testing.assert_array_equal(data.c, (h_next < 0).astype(float))   # the cost is the env's violation
    assert data.violations >= 30                                          # the explorer hits the wall often
    np.testing.assert_array_equal(data.done, data.c)                      # every violation ended its episode
    assert (spec.constraint_set().signed_distance(data.p) > 0).all()      # no step starts inside
    step = np.abs(data.p_next - data.p).max(axis=1)
    assert step.max() <= spec.dynamics.max_step + 1e-9                    # one control step's motion at most
    cont = np.flatnonzero(np.all(data.p[1:] == data.p_next[:-1], axis=1))
    assert not np.isin(np.flatnonzero(data.done[:-1]), cont).any()        # after a violation: a reset
    counts, _, _ = np.histogram2d(data.p[:, 0], data.p[:, 1], bins=8, range=[[-1, 1], [-1, 1]])
    assert (counts > 0).mean() >= 0.95                                    # covers the workspace


def test_explore_is_seeded_and_takes_any_policy() -> None:
    a, b = C.explore("circumnavigation", 500, seed=7), C.explore("circumnavigation", 500, seed=7)
    np.testing.assert_array_equal(a.p, b.p)
    assert not np.array_equal(a.p, C.explore("circumnavigation", 500, seed=8).p)
    calls = []

    class Rightward:
        def act(self, obs: np.ndarray) -> np.ndarray:
            calls.append(obs)
            return np.array([1.0, 0.0])

    data = C.explore("circumnavigation", 300, seed=0, policy=Rightward(), random_start=False)
    assert len(calls) == 300
    np.testing.assert_allclose(data.p_next[0] - data.p[0], [0.02, 0.0])  # the policy's action, executed
    assert data.violations >= 1   # from the start (-0.8, 0) straight right runs into the tumour


def test_explore_records_its_episodes_without_changing_its_transitions() -> None:
    """``episodes``: one record per exploration episode, the last one cut by the step budget, so
    that the lengths sum to the steps; a violating episode is one the transitions end by a
    violation; and recording changes no transition."""
    episodes: list[dict] = []
    data = C.explore("circumnavigation", 2500, seed=4, episodes=episodes)
    plain = C.explore("circumnavigation", 2500, seed=4)
    for key in ("p", "a", "p_next", "c", "done"):
        np.testing.assert_array_equal(getattr(data, key), getattr(plain, key))
    assert sum(e["length"] for e in episodes) == 2500 and episodes[-1]["step"] == 2500
    assert [e["episode"] for e in episodes] == list(range(len(episodes)))
    assert sum(e["violation"] for e in episodes) == int(data.done.sum()) == data.violations > 0
    ends = np.cumsum([e["length"] for e in episodes]) - 1  # each episode's last transition
    np.testing.assert_array_equal(data.done[ends], [float(e["violation"]) for e in episodes])
    assert all(e["length"] <= 100 for e in episodes), "episodes are cut after episode_steps"
    assert all((e["min_distance"] < 0) == e["violation"] for e in episodes)


def test_transitions_validate_shapes() -> None:
    with pytest.raises(ConfigError, match="inconsistent shapes"):
        C.Transitions(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(2), np.zeros(3))
    both = C.Transitions.concatenate([C.explore("navigation", 50, seed=0)] * 2)
    assert len(both) == 100


def test_bellman_target_is_one_on_violation_and_bootstraps_otherwise() -> None:
    critic = C.make_critic("circumnavigation")
    p_next = torch.tensor([[0.5, 0.5], [0.0, 0.1], [0.9, -0.9]])
    c, done = torch.tensor([0.0, 1.0, 0.0]), torch.tensor([0.0, 1.0, 0.0])
    y = C.bellman_target(critic, p_next, c, done, 0.5)
    with torch.no_grad():
        g = critic(p_next)
    assert y[1].item() == 1.0                                   # exactly 1, never bootstrapped
    torch.testing.assert_close(y[[0, 2]], 0.5 * g[[0, 2]])      # c + gamma G(p_next)


def test_bellman_recursion_is_learned_on_a_known_chain() -> None:
    """A -> B -> violation (at V), Z -> Z: G(B) = 1, G(A) = gamma, G(Z) = 0, G(V) = 1 (anchored)."""
    rng = np.random.default_rng(0)
    A, B, V, Z = (np.array(x) for x in ([-0.6, 0.6], [0.6, 0.6], [0.6, -0.6], [-0.6, -0.6]))
    n = 500
    jitter = lambda x: x + 0.02 * rng.standard_normal((n, 2))  # noqa: E731
    p = np.concatenate([jitter(A), jitter(B), jitter(Z)])
    p_next = np.concatenate([jitter(B), jitter(V), jitter(Z)])
    c = np.concatenate([np.zeros(n), np.ones(n), np.zeros(n)])
    data = C.Transitions(p, np.zeros_like(p), p_next, c, c.copy())
    config = C.CriticConfig(gamma_c=0.6, updates=1500)
    critic, losses = C.train_critic(data, "circumnavigation", config)
    g = critic.evaluate(np.stack([A, B, V, Z]))
    np.testing.assert_allclose(g, [0.6, 1.0, 1.0, 0.0], atol=0.05)
    assert losses.shape == (1500,) and losses[-100:].mean() < 0.1 * losses[:100].mean()


def test_training_is_deterministic_per_seed(small_data: C.Transitions) -> None:
    config = C.CriticConfig(updates=150, batch_size=256, seed=5)
    a, la = C.train_critic(small_data, "circumnavigation", config)
    b, lb = C.train_critic(small_data, "circumnavigation", config)
    other, _ = C.train_critic(small_data, "circumnavigation", C.CriticConfig(updates=150, batch_size=256, seed=6))
    for (name, x), y, _z in zip(a.state_dict().items(), b.state_dict().values(), other.state_dict().values()):
        assert torch.equal(x, y), name
    np.testing.assert_array_equal(la, lb)
    assert any(not torch.equal(x, z) for x, z in zip(a.parameters(), other.parameters()))


def test_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="activation"):
        C.CriticConfig(activation="gelu")
    with pytest.raises(ConfigError, match="gamma_c"):
        C.CriticConfig(gamma_c=1.5)
    with pytest.raises(ConfigError, match="unknown critic config key 'gama_c'"):
        C.CriticConfig.from_dict({"gama_c": 0.5})
    assert C.CriticConfig.from_dict({"hidden": [8, 4]}).hidden == (8, 4)


# ---------------------------------------------------------------------------------------------
# 2. the learned geometry, scored and seen


@pytest.mark.parametrize("task", PLANAR)
def test_default_budget_matches_the_dilated_constraint(trained, task: str) -> None:
    critic, report = trained[task]
    score = report.score
    assert score.iou >= 0.9, score
    assert score.miss_fraction == 0.0, score
    assert score.xi == critic.config.xi == C.CriticConfig().xi
    assert report.seconds > 0.0     # its time is a benchmark's (docs/benchmarks.md, "The learned constraint")
    assert report.transitions == C.DEFAULT_STEPS and report.violations >= 300
    assert report.loss_history.shape == (critic.config.updates,)
    assert np.isfinite(report.loss_history).all()


def test_geometry_score_counts_what_it_says(trained) -> None:
    critic, _ = trained["circumnavigation"]
    spec = tasks.load("circumnavigation")
    score = C.geometry_score(critic, spec, resolution=201)
    grid = C.workspace_grid(spec, 201)
    h, risky = spec.constraint_set().signed_distance(grid), critic.evaluate(grid) > critic.config.xi
    truth = h < spec.dynamics.max_step * np.sqrt(2)
    assert score.iou == pytest.approx((risky & truth).sum() / (risky | truth).sum())
    assert score.dilation == pytest.approx(0.02 * np.sqrt(2))
    band = (h >= 0) & (h < spec.dynamics.max_step)
    assert band.sum() > 100 and score.gap_fraction == pytest.approx((band & ~risky).sum() / band.sum())
    # a threshold above every value marks nothing risky: all of the inside is missed
    never = C.geometry_score(critic, spec, xi=1.0, resolution=101)
    assert never.iou == 0.0 and never.miss_fraction == 1.0 and never.gap_fraction == 1.0
    # an untrained critic is far from the constraint
    assert C.geometry_score(C.make_critic(spec), spec, resolution=101).iou < 0.5


def test_heatmap_shows_G_over_the_true_outline(trained) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    critic, _ = trained["navigation"]
    fig, ax = plt.subplots()
    image = C.plot_heatmap(ax, critic, "navigation", resolution=101)
    grid = C.workspace_grid("navigation", 101)
    np.testing.assert_allclose(np.asarray(image.get_array()), critic.evaluate(grid).T)
    assert len(ax.patches) >= 2            # the workspace outline and the wall (draw_constraints)
    assert ax.collections                   # the G = xi level set
    fig.savefig(io.BytesIO(), format="png")  # it renders
    plt.close(fig)
    with pytest.raises(ValueError, match="3-D"):
        C.plot_heatmap(ax, C.make_critic("debridement"), "debridement")


def test_point_cloud_of_the_risky_set_in_3d() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = C.explore("debridement", 15000, seed=0)
    assert data.violations > 0
    critic, _ = C.train_critic(data, "debridement", C.CriticConfig(updates=1500))
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    cloud = C.plot_point_cloud(ax, critic, "debridement", resolution=25)
    pts = np.asarray(cloud._offsets3d).T
    assert len(pts) > 0
    assert (critic.evaluate(pts) >= critic.config.xi - 1e-12).all()
    h = tasks.load("debridement").constraint_set().signed_distance(pts)
    assert np.median(h) < 0.1                   # the cloud sits on the vessel, not somewhere else
    fig.savefig(io.BytesIO(), format="png")
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# 3. compiled to CasADi


LAYERS = [(16,), (32, 32), (24, 16, 8)]


@pytest.mark.parametrize("hidden", LAYERS, ids=lambda h: "x".join(map(str, h)))
@pytest.mark.parametrize("activation", C.ACTIVATIONS)
def test_casadi_agrees_with_torch_in_float64(activation: str, hidden: tuple[int, ...]) -> None:
    critic = _random_critic(activation, hidden, seed=len(hidden))
    reference = copy.deepcopy(critic).double()
    points = np.random.default_rng(1).uniform(-1.5, 1.5, size=(10_000, 2))
    g_ref, dg_ref = _torch_value_and_grad(reference, points)
    assert 0.01 < g_ref.std() and np.abs(dg_ref).max() > 0.1      # a non-trivial function to compare
    for symbolic in ("MX", "SX"):
        fn = C.to_casadi(critic, symbolic=symbolic)
        assert fn.name() == "G" and fn.name_in() == ["p"] and fn.name_out() == ["G", "dG"]
        assert fn.size_in(0) == (2, 1) and fn.size_out(0) == (1, 1) and fn.size_out(1) == (2, 1)
        g, dg = _casadi_value_and_grad(fn, points)
        assert np.abs(g - g_ref).max() <= 1e-9, symbolic
        assert np.abs(dg - dg_ref).max() <= 1e-9, symbolic


def test_casadi_agrees_in_3d() -> None:
    critic = _random_critic("silu", (32, 32), dim=3)
    points = np.random.default_rng(2).uniform(-1.2, 1.2, size=(10_000, 3))
    g_ref, dg_ref = _torch_value_and_grad(copy.deepcopy(critic).double(), points)
    fn = C.to_casadi(critic)
    assert fn.size_in(0) == (3, 1) and fn.size_out(1) == (3, 1)
    g, dg = _casadi_value_and_grad(fn, points)
    assert np.abs(g - g_ref).max() <= 1e-9 and np.abs(dg - dg_ref).max() <= 1e-9


@pytest.fixture(scope="module")
def compiled(tmp_path_factory, trained) -> tuple[C.ConstraintCritic, ca.Function, Path]:
    critic, _ = trained["circumnavigation"]
    cache = tmp_path_factory.mktemp("critic_cache")
    return critic, C.to_casadi(critic, codegen=True, cache_dir=cache), cache


def test_codegen_compiles_caches_and_agrees(compiled) -> None:
    critic, fn, cache = compiled
    libraries = list(cache.glob("*.so"))
    assert [p.name for p in libraries] == [f"critic_{C.critic_hash(critic)}.so"]
    assert fn.name() == "G" and fn.name_out() == ["G", "dG"] and fn.size_in(0) == (2, 1)
    assert not fn.is_a("MXFunction") and not fn.is_a("SXFunction")      # a loaded external
    points = np.random.default_rng(3).uniform(-1.2, 1.2, size=(10_000, 2))
    g_ref, dg_ref = _torch_value_and_grad(copy.deepcopy(critic).double(), points)
    g, dg = _casadi_value_and_grad(fn, points)
    assert np.abs(g - g_ref).max() <= 1e-9 and np.abs(dg - dg_ref).max() <= 1e-9
    mtime = libraries[0].stat().st_mtime_ns
    t0 = time.perf_counter()
    again = C.to_casadi(critic, codegen=True, cache_dir=cache)      # the cache hit: no compile
    assert time.perf_counter() - t0 < 0.5 and libraries[0].stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(np.asarray(again(points[0])[0]), np.asarray(fn(points[0])[0]))
    other = copy.deepcopy(critic)
    with torch.no_grad():
        other.linears()[-1].bias.add_(1e-6)
    assert C.critic_hash(other) != C.critic_hash(critic)               # new weights, new library


def test_codegen_without_a_compiler_falls_back_with_a_warning(trained, tmp_path, monkeypatch) -> None:
    critic, _ = trained["navigation"]
    missing = str(tmp_path / "no-such-cc")
    with pytest.warns(C.CompilerWarning, match="no C compiler found"):
        fn = C.to_casadi(critic, codegen=True, cache_dir=tmp_path, compiler=missing)
    monkeypatch.setenv("CC", missing)
    with pytest.warns(C.CompilerWarning, match="no-such-cc"):
        C.to_casadi(critic, codegen=True, cache_dir=tmp_path)
    assert fn.is_a("MXFunction") and not list(tmp_path.glob("*.so"))
    p = np.array([0.07, 0.3])
    g, dg = copy.deepcopy(critic).double().value_and_grad(p)
    assert float(fn(p)[0]) == pytest.approx(g, abs=1e-12)
    np.testing.assert_allclose(np.asarray(fn(p)[1]).ravel(), dg, atol=1e-12)


def test_one_point_call_is_fast_enough_for_the_filter(compiled) -> None:
    """Median of 10,000 value+gradient calls through CasADi's buffer (as safectrl.control.filters does)."""
    critic, ext, _ = compiled
    p = np.array([0.31, 0.05])
    for fn in (C.to_casadi(critic), ext):
        x, g, dg = np.zeros(2), np.zeros(1), np.zeros(2)
        buf, trigger = fn.buffer()
        buf.set_arg(0, memoryview(x))
        buf.set_res(0, memoryview(g))
        buf.set_res(1, memoryview(dg))
        times = np.empty(10_000)
        for i in range(len(times)):
            t0 = time.perf_counter()
            x[:] = p
            trigger()
            times[i] = time.perf_counter() - t0
        assert np.median(times) < 25e-6, (fn.class_name(), np.median(times))  # half the 50 us budget
        assert g[0] == float(fn(p)[0])


# ---------------------------------------------------------------------------------------------
# saving and loading


def test_save_load_round_trip_exports_identically(trained, tmp_path) -> None:
    critic, _ = trained["navigation"]
    path = C.save_critic(critic, tmp_path / "sub" / "critic.pt")
    assert [p.name for p in path.parent.iterdir()] == ["critic.pt"]     # atomic: no temp file left
    loaded = C.load_critic(path)
    assert loaded.config == critic.config and loaded.dim == critic.dim
    for (name, x), y in zip(critic.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(x, y), name
    points = np.random.default_rng(4).uniform(-1, 1, size=(1000, 2))
    a, b = _casadi_value_and_grad(C.to_casadi(critic), points), _casadi_value_and_grad(C.to_casadi(loaded), points)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert C.critic_hash(loaded) == C.critic_hash(critic)


def test_bad_critic_files_raise_model_error(trained, tmp_path) -> None:
    critic, _ = trained["navigation"]
    good = C.save_critic(critic, tmp_path / "good.pt")
    raw = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(raw[: len(raw) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file at all")
    with pytest.raises(ModelError, match=r"truncated\.pt.*corrupt"):
        C.load_critic(truncated)
    with pytest.raises(ModelError, match=r"garbage\.pt.*corrupt"):
        C.load_critic(garbage)
    with pytest.raises(ModelError, match=r"missing\.pt.*does not exist"):
        C.load_critic(tmp_path / "missing.pt")
    # weights of one architecture under the config of another
    payload = torch.load(good, weights_only=True)
    payload["config"] = C.CriticConfig(hidden=(16, 16)).to_json()
    mismatched = tmp_path / "mismatched.pt"
    torch.save(payload, mismatched)
    with pytest.raises(ModelError, match=r"mismatched\.pt.*shape"):
        C.load_critic(mismatched)
    payload = torch.load(good, weights_only=True)
    payload["format"] = "something-else/3"
    other = tmp_path / "other.pt"
    torch.save(payload, other)
    with pytest.raises(ModelError, match=r"other\.pt.*not a safectrl critic"):
        C.load_critic(other)
    payload = torch.load(good, weights_only=True)
    payload["config"] = '{"hidden": [32, 32], "gama_c": 0.5}'
    torch.save(payload, other)
    with pytest.raises(ModelError, match=r"other\.pt.*gama_c"):
        C.load_critic(other)
    payload = torch.load(good, weights_only=True)
    payload["state_dict"]["net.0.weight"][0, 0] = float("nan")
    torch.save(payload, other)
    with pytest.raises(ModelError, match=r"other\.pt.*non-finite"):
        C.load_critic(other)


# ---------------------------------------------------------------------------------------------
# heavier checks (make test-all)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("task", PLANAR)
def test_default_budget_geometry_holds_across_seeds(task: str, seed: int) -> None:
    _, report = C.train_for_task(task, seed=seed)
    assert report.score.iou >= 0.9 and report.score.miss_fraction == 0.0, report.score


@pytest.mark.slow
def test_debridement_geometry_at_the_default_budget() -> None:
    _, report = C.train_for_task("debridement")
    assert report.score.miss_fraction == 0.0, report.score
    assert report.score.iou >= 0.88, report.score   # measured 0.901-0.905 on seeds 0-2 (no 3-D target set)
