"""A finished run read back: the spec it was made with (:func:`spec_from_run`: its recorded
settings, never today's defaults; a run recorded before settings were rebuilt from its method's
:class:`~safectrl.experiments.catalogue.Legacy`), the check that a spec is that run's
(:func:`check_recorded`), and its controllers rebuilt from its folder (``safectrl evaluate``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from safectrl.errors import ConfigError, ModelError
from safectrl.experiments.catalogue import METHODS, imported, method
from safectrl.experiments.episodes import Controller, Controllers
from safectrl.experiments.settings import settings_dict
from safectrl.validation import check_settings
from safectrl.experiments.spec import BEFORE_RECORDED, Budget, RunSpec
from safectrl.store.results import read_config


# ---------------------------------------------------------------------------------------------
# A finished run's spec, read back

LEGACY_BUDGET_KEYS = ("mpc_horizon",)
"""Budget keys of runs recorded before method settings were (``mpc_horizon``: now a setting; the
catalogue entry's :class:`~safectrl.experiments.catalogue.Legacy` says of which method)."""

LEGACY_SETTINGS: dict[str, dict[str, Any]] = {name: dict(m.legacy.settings) for name, m in METHODS.items()}
"""The settings of a run recorded before settings were (a ``config.json`` without ``settings``),
by method: the module constants of that code, written out so that such a run is rebuilt as it
ran, never with today's defaults. A view of the catalogue entries' ``legacy``
(:class:`~safectrl.experiments.catalogue.Legacy`), which also maps the settings that were budget
fields then (``mpc_critic``'s horizon was the budget's ``mpc_horizon``). Budget-dependent values
(``learning_starts``, ``n_steps``, ...) were derived from the budget as they still are."""


def spec_from_run(folder: str | Path) -> RunSpec:
    """The RunSpec a run folder was made with, from its ``config.json``: its label and its
    recorded settings (never today's defaults), rooted where the folder is now
    (``<root>/<task>/<label>/seed=<k>``): a comparison folder moved or copied elsewhere still
    finds its shared stages. A method of the user's own is imported again from its recorded path
    (``method_from``): a ConfigError names it when it does not import here."""
    folder = Path(folder)
    cfg = read_config(folder)
    source = str(folder / "config.json")
    raw_budget = dict(cfg["budget"])
    for key, value in BEFORE_RECORDED.items():  # recorded before the field: as the run was made
        raw_budget.setdefault(key.removeprefix("budget."), value)
    budget = check_settings(Budget, {k: v for k, v in raw_budget.items() if k not in LEGACY_BUDGET_KEYS},
                            source=source, section="budget")
    source_of = cfg.get("method_from")  # a method of the user's own: imported again from its path
    if source_of is None:
        entry = method(cfg["method"])
    else:
        entry = imported(cfg["method"], source_of, where=f"{source} (method {cfg['method']!r})").method
    if "settings" in cfg:
        settings = check_settings(entry.config, cfg["settings"], source=source, section="settings")
    else:
        settings = check_settings(entry.config, entry.legacy(raw_budget),
                                  source=f"{source} (recorded before settings were)", section="settings")
    sweep = (cfg.get("variant") or {}).get("sweep")
    return RunSpec(cfg["task"], entry.name, int(cfg["seed"]), budget, embodiment=cfg.get("embodiment"),
                   reward_mode=cfg.get("reward_mode"), root=str(folder.resolve().parents[2]),
                   label=cfg.get("label", entry.name), settings=settings,
                   sweep=None if not sweep else (sweep["setting"], sweep["value"]), method_from=source_of)


# ---------------------------------------------------------------------------------------------
# Rebuilding a finished run's controllers (safectrl evaluate)


def recorded_settings(spec: RunSpec) -> dict[str, Any]:
    """The settings ``spec``'s run folder records, resolved as the runner records them
    (``config.json`` ``settings``; a run recorded before settings were: its method's
    :class:`Legacy` settings). A folder without a readable ``config.json`` is a ConfigError."""
    path = spec.store.path / "config.json"
    try:
        cfg = spec.store.config()
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist: {spec.name} is not a run in {spec.root}; run it first "
                          "(safectrl compare or safectrl train)") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{path} cannot be read ({type(exc).__name__}: {exc}); the run is corrupt: rerun it "
                          "(safectrl compare redoes it)") from None
    if not isinstance(cfg, dict):
        raise ConfigError(f"{path} is not a run's config; rerun the run")
    if "settings" in cfg:
        return cfg["settings"] if isinstance(cfg["settings"], dict) else {}
    entry = method(spec.method, spec.method_from)
    old = check_settings(entry.config, entry.legacy(cfg.get("budget") or {}),
                         source=f"{path} (recorded before settings were)", section="settings")
    return settings_dict(old.resolved(spec))


def _plain(v: Any) -> Any:
    return [_plain(x) for x in v] if isinstance(v, (list, tuple)) else v


def check_recorded(spec: RunSpec) -> None:
    """Refuse to rebuild a run with other settings than its folder records: a ConfigError naming
    the run, each key that differs (recorded and requested value) and the fix, a spec rebuilt
    from the folder (:func:`~safectrl.experiments.spec.spec_from_run`)."""
    recorded, requested = recorded_settings(spec), settings_dict(spec.resolved_settings)
    absent = "(absent)"
    diff = [(k, recorded.get(k, absent), requested.get(k, absent)) for k in sorted(set(recorded) | set(requested))
            if _plain(recorded.get(k, absent)) != _plain(requested.get(k, absent))]
    if diff:
        keys = "; ".join(f"{k}: recorded {old!r}, this spec {new!r}" for k, old, new in diff)
        raise ConfigError(f"run {spec.name} in {spec.root} was made with other settings than this spec's ({keys}); "
                          f"its controller is rebuilt only as it ran: take the spec from its folder, "
                          f"spec_from_run({str(spec.store.path)!r}) (safectrl evaluate does)")


def load_controllers(spec: RunSpec) -> Controllers:
    """A finished run's controllers (as deployed, and the policy alone where the method has
    one), rebuilt from its checkpoint, the shared stages and its recorded settings. ``spec``'s
    settings must be those the folder records (:func:`check_recorded`: a ConfigError otherwise;
    :func:`~safectrl.experiments.spec.spec_from_run` gives them)."""
    check_recorded(spec)
    return method(spec.method, spec.method_from).load(spec)


def load_controller(spec: RunSpec, *, unfiltered: bool = False) -> Controller:
    """A finished run's final controller (``unfiltered``: its learned policy alone)."""
    found = load_controllers(spec)
    if not unfiltered:
        return found.act
    if found.act_unfiltered is None:
        have = ", ".join(n for n, m in METHODS.items() if m.unfiltered)
        raise ConfigError(f"method {spec.method!r} has no policy apart from its controller; "
                          f"an unfiltered evaluation exists for: {have}")
    return found.act_unfiltered


def checkpoint_problem(folder: str | Path) -> str | None:
    """Why a finished run's saved weights (``checkpoint/*.pt``) do not load as its method loads
    them, naming the file; None when they do, or when it saved none. Each file is read as the
    loaders read it (:func:`~safectrl.experiments.episodes.load_state`: torch with
    ``weights_only``, the run-checkpoint format, a table of tensors); then, when the run's spec
    can be rebuilt from its config and every shared stage its method reads is sealed here, its
    controllers are rebuilt (:func:`load_controllers`: the weights fitted to the network its
    recorded settings build). Without those stages that last step is left out: it would compute
    them."""
    from safectrl.errors import SafeCtrlError
    from safectrl.experiments.episodes import load_state
    from safectrl.experiments.stages import stages_sealed

    folder = Path(folder)
    names = sorted(p.stem for p in (folder / "checkpoint").glob("*.pt"))
    if not names:
        return None
    try:
        for name in names:
            load_state(folder / "checkpoint", name)
    except ModelError as exc:
        return str(exc)
    try:
        spec = spec_from_run(folder)
    except SafeCtrlError:
        return None  # an old config the loader cannot rebuild from: the files themselves read
    if not stages_sealed(spec, method(spec.method).stages):
        return None
    try:
        load_controllers(spec)
    except SafeCtrlError as exc:
        return str(exc)
    except RuntimeError as exc:
        mismatch = weights_mismatch(exc, folder)
        if mismatch is None:
            raise
        return str(mismatch)
    return None


def weights_mismatch(exc: RuntimeError, folder: str | Path) -> ModelError | None:
    """torch's refusal of saved weights of other shapes than the network a run's recorded settings
    build (``load_state_dict``) as a ModelError naming the run's checkpoint folder and the fix;
    None for any other RuntimeError."""
    text = str(exc)
    if "Error(s) in loading state_dict" not in text:
        return None
    detail = next((line.strip() for line in text.splitlines()[1:] if line.strip()), text.splitlines()[0])
    return ModelError(f"{Path(folder) / 'checkpoint'}: the saved weights do not fit the network the run's "
                      f"config.json builds ({detail}); the checkpoint is from another run or other settings: "
                      "rerun the run")


__all__ = ["LEGACY_BUDGET_KEYS", "LEGACY_SETTINGS", "check_recorded", "checkpoint_problem", "load_controller",
           "load_controllers", "recorded_settings", "spec_from_run", "weights_mismatch"]
