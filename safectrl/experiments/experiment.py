"""Experiments as files: a TOML file names the tasks, seeds, budget and the methods with their
settings, variants and sweeps; :func:`load_experiment` validates it as strictly as a task file.

    [experiment]
    name = "xi_sweep"                 # default: the file's stem
    tasks = ["circumnavigation"]      # names or task files (relative to this file); default: all
    seeds = 3                         # a count (seeds 0, 1, 2) or a list [0, 3, 7]
    methods = ["un", "ser"]           # or "all"; default: those with a [methods.*] table (all, if none)
    reward_mode = "shaped"            # optional: sparse, shaped, dense or geodesic (default: each task's own)
    embodiment = "point"              # optional: point, psm, ur5 or panda (default: each task's own)

    [budget]                          # the Budget fields; the rest keep their defaults
    train_steps = 3000

    [methods.ser]                     # a method's settings; a method listed with no table runs at defaults
    behaviour = "guide"

    [variants.ser_xi005]              # the same method with other settings, under its own label
    method = "ser"
    xi = 0.05

    [variants.ser_pull]
    method = "ser"
    pull_weight = [0.0, 0.5, 1.0]     # a sweep: one variant per value

    [methods.rrl.budget]              # this label's own budget values (the rest: [budget]'s)
    train_steps = 20_000

A setting given as a list is a **sweep**: each value becomes a variant labelled
``<label>_<setting><value>`` (``ser_xi0.05``, ``ser_pull_pull_weight0.5``; a list value's entries
are joined with ``x``: ``un_hidden_sizes64x64``), where ``<label>`` is the method's name or the
variant's label. A table sweeps one setting. A setting whose value is itself a list
(``tuple[int, ...]``) is swept by a list of lists; the budget is shared by every run and cannot
be swept. A variant starts from its method's defaults (not from ``[methods.<name>]``).

A ``budget`` table inside a method's or a variant's table (``[methods.ser.budget]``,
``[variants.ser_xi005.budget]``) gives that label's runs their own values of some budget fields,
the others coming from ``[budget]``. A change from the command line (``--set budget.KEY=...``,
``--train-steps``) applies to every label, its own budget too.
A learner slower to converge gets more steps, a cheap one fewer, in one comparison: each run
records the budget it ran with, and a changed one makes its run "changed" as any setting does.

The ``quick``, ``demo`` and ``paper`` profiles are experiment files shipped in the package
(``safectrl/experiments/profiles/``); ``load_experiment("quick")`` loads one by name.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

from safectrl import tasks as task_files
from safectrl.errors import ConfigError, SafeCtrlError
from safectrl.experiments.catalogue import METHODS
from safectrl.experiments.settings import (
    Override, Run, apply_override, check_key, check_settings, check_value, closest, expand, field_types,
    is_sequence_type, is_sweep, parse_override, settings_dict,
)
from safectrl.experiments.spec import Budget, RunSpec
from safectrl.tasks.spec import RewardMode

PROFILES_DIR = Path(__file__).resolve().parent / "profiles"
"""The experiment files shipped in the package (``quick.toml``, ``demo.toml``, ``paper.toml``)."""

SECTIONS = ("experiment", "budget", "methods", "variants")
"""The top-level tables of an experiment file."""

MAX_SEEDS = 1_000_000
"""The largest seed count an experiment may give (a grid of more than 10,000 runs also asks the
command line for ``--yes``)."""

_LABEL = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")


@dataclass(frozen=True)
class ExperimentTable:
    """The ``[experiment]`` table of an experiment file."""

    name: str = ""
    """The experiment's name (default: the file's stem)."""
    description: str = ""
    """A sentence saying what the experiment is for."""
    tasks: tuple[str, ...] = ()
    """Built-in task names or task files (a relative path is relative to the experiment file);
    empty: every built-in task."""
    seeds: int | tuple[int, ...] = field(default=3, metadata={"range": (0, None)})
    """A count N (seeds 0..N-1, 1 <= N <= 1,000,000) or a list of seeds (each >= 0)."""
    methods: tuple[str, ...] | Literal["all"] | None = None
    """The catalogue methods to run at their ``[methods.<name>]`` settings, or ``"all"``; default:
    those with a table, or every method when the file has no table and no variant."""
    reward_mode: RewardMode | None = None
    """Override every task's reward mode (default: each task file's own)."""
    embodiment: Literal["point", "psm", "ur5", "panda"] | None = None
    """Run every task on this embodiment (default: each task's own); each task must declare it."""


@dataclass(frozen=True)
class Experiment:
    """A validated experiment: every (task, run, seed) of it is one run of the grid."""

    name: str
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    budget: Budget
    runs: tuple[Run, ...]
    embodiment: str | None = None
    reward_mode: str | None = None
    source: str = "<dict>"
    description: str = ""
    budgets: Mapping[str, Budget] = field(default_factory=dict)
    """The labels with a budget of their own (``[methods.<name>.budget]``,
    ``[variants.<label>.budget]``); every other label runs at :attr:`budget`."""

    def budget_of(self, label: str) -> Budget:
        """The budget the runs of ``label`` are made with."""
        return self.budgets.get(label, self.budget)

    @property
    def labels(self) -> list[str]:
        return [r.label for r in self.runs]

    @property
    def size(self) -> int:
        """The number of runs of the grid."""
        return len(self.tasks) * len(self.runs) * len(self.seeds)

    def specs(self, root: str | Path = "runs") -> list[RunSpec]:
        """One :class:`~safectrl.experiments.spec.RunSpec` per task x run x seed, under ``root``."""
        return [RunSpec(task, run.method, seed, self.budget_of(run.label), embodiment=self.embodiment,
                        reward_mode=self.reward_mode,
                        root=str(root), label=run.label, settings=run.settings, sweep=_spec_sweep(run.sweep),
                        stage_seeds=self.seeds)
                for task in self.tasks for run in self.runs for seed in self.seeds]

    def settings_table(self) -> dict[str, dict[str, Any]]:
        """Each label's resolved settings as plain data."""
        return {r.label: settings_dict(r.settings) for r in self.runs}


def _spec_sweep(sweep: dict[str, Any] | None) -> tuple[str, Any] | None:
    """A run's sweep record as RunSpec holds it: ``(setting, value)``, a list value as a tuple."""
    if sweep is None:
        return None
    value = sweep["value"]
    return sweep["setting"], tuple(value) if isinstance(value, list) else value


# ---------------------------------------------------------------------------------------------
# Files and names


def method_configs() -> dict[str, Any]:
    """The catalogue's config class of every method, by name."""
    return {name: method.config for name, method in METHODS.items()}


def profile_names() -> list[str]:
    """The experiment files shipped in the package."""
    return sorted(p.stem for p in PROFILES_DIR.glob("*.toml"))


def resolve_experiment(path_or_name: str | Path) -> Path:
    """A profile name (``"quick"``) or a path to an experiment file, as a path that exists."""
    text = str(path_or_name)
    if text.endswith(".toml") or "/" in text or "\\" in text:
        path = Path(text)
        if not path.is_file():
            raise ConfigError(f"experiment file '{path}' does not exist; give a path to a .toml file or a profile "
                              f"({', '.join(profile_names())})")
        return path
    path = PROFILES_DIR / f"{text}.toml"
    if not path.is_file():
        near = closest(text, profile_names())
        hint = f" Did you mean {near!r}?" if near else ""
        raise ConfigError(f"unknown profile {text!r}.{hint} Profiles: {', '.join(profile_names())}; "
                          f"or give a path to an experiment .toml file.")
    return path


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML file's tables; a file that is not UTF-8 text or not TOML is a ConfigError."""
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {exc.start} is not UTF-8): an experiment file "
                          f"is TOML text") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except (ValueError, RecursionError) as exc:  # a 5,000-digit integer, thousands of nested brackets
        raise ConfigError(f"{path}: not valid TOML: {type(exc).__name__}: {str(exc)[:120]}") from None


def load_experiment(path_or_name: str | Path, *, overrides: Sequence[Override | str] = (),
                    select: Sequence[str] | None = None, select_source: str = "--methods",
                    catalogue: Mapping[str, Any] | None = None) -> Experiment:
    """Load and validate an experiment file (a path, or a profile's name).

    ``overrides`` (``"ser.xi=0.05"`` or :class:`~safectrl.experiments.settings.Override`) are
    written into the file's tables before validation, as if the file said them, each checked on
    its own first so that an error names it. ``select`` keeps the runs with those labels (a
    catalogue method's name selects its run, or its variants, or adds it at its settings).
    ``catalogue`` maps method names to config classes (default: the method catalogue's)."""
    path = resolve_experiment(path_or_name)
    return experiment_from_dict(read_toml(path), source=str(path), folder=path.parent, default_name=path.stem,
                                overrides=overrides, select=select, select_source=select_source, catalogue=catalogue)


def _table(raw: Any, key: str, source: str) -> dict[str, Any]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: key '{key}': expected a table ([{key}]), got {raw!r}")
    return raw


def _tables_of(raw: dict[str, Any], key: str, source: str) -> dict[str, dict[str, Any]]:
    out = _table(raw.get(key), key, source)
    for name, value in out.items():
        _table(value, f"{key}.{name}", source)
    return out


def experiment_from_dict(raw: Mapping[str, Any], *, source: str = "<dict>", folder: Path | None = None,
                         default_name: str = "experiment", overrides: Sequence[Override | str] = (),
                         select: Sequence[str] | None = None, select_source: str = "--methods",
                         catalogue: Mapping[str, Any] | None = None) -> Experiment:
    """Validate an experiment given as parsed TOML (see :func:`load_experiment`)."""
    configs = dict(catalogue) if catalogue is not None else method_configs()
    raw = dict(raw)
    for key in raw:
        if key not in SECTIONS:
            near = closest(key, SECTIONS)
            raise ConfigError(f"{source}: key '{key}': unknown table" + (f"; did you mean '{near}'?" if near else "")
                              + f" (valid tables: {', '.join(SECTIONS)})")
    for key in ("experiment", "budget"):
        _table(raw.get(key), key, source)
    file_methods = _tables_of(raw, "methods", source)
    for name in file_methods:
        _known_method(name, configs, source, f"methods.{name}")
    variants = _tables_of(raw, "variants", source)
    for label, table in variants.items():
        _check_label(label, configs, source)
        if "method" not in table:
            dotted = any(isinstance(v, dict) for v in table.values())
            hint = f' (a label with a dot is quoted: [variants."{label}.{next(iter(table))}"])' if dotted else ""
            raise ConfigError(f"{source}: key 'variants.{label}.method': missing; expected the catalogue method this "
                              f"variant runs (one of {', '.join(configs)}){hint}")
        if not isinstance(table["method"], str):
            raise ConfigError(f"{source}: key 'variants.{label}.method': expected a string, got {table['method']!r}")
        _known_method(table["method"], configs, source, f"variants.{label}.method")
    if folder is not None:  # a task file named by the experiment file is relative to it
        exp_raw = dict(_table(raw.get("experiment"), "experiment", source))
        if isinstance(exp_raw.get("tasks"), list):
            exp_raw["tasks"] = [_relative_task(t, folder) for t in exp_raw["tasks"]]
            raw["experiment"] = exp_raw

    origin: dict[tuple[str, str], str] = {}  # (table, key) -> the override that set it
    given = [parse_override(o) if isinstance(o, str) else o for o in overrides]
    for ov in given:
        section, cls = _override_target(ov, configs, variants)
        tp, f = check_key(cls, ov.key, source=ov.text, section=section)
        values = ov.value if section.startswith(("methods.", "variants.")) and is_sweep(tp, ov.value) else [ov.value]
        for v in values:
            check_value(tp, v, key=f"{section}.{ov.key}", source=ov.text, meta=f.metadata)
        origin[(section, ov.key)] = ov.text
        raw = apply_override(raw, ov)

    def src(section: str, key: str) -> str:
        return origin.get((section, key), source)

    exp = check_settings(ExperimentTable, raw.get("experiment"), source=source, section="experiment")
    tasks = _check_tasks(exp, src("experiment", "tasks"), src("experiment", "embodiment"))
    seeds = _check_seeds(exp.seeds, src("experiment", "seeds"))
    budget_raw = _table(raw.get("budget"), "budget", source)
    budget_types = field_types(Budget)
    for key, value in budget_raw.items():
        if key in budget_types and isinstance(value, list) and not is_sequence_type(budget_types[key][0]):
            raise ConfigError(f"{src('budget', key)}: key 'budget.{key}': the budget is shared by every run and cannot "
                              f"be swept; sweep a method's setting, or run a second experiment with another --out")
    budget = check_settings(Budget, budget_raw, source=source, section="budget")

    own_budgets: dict[str, Budget] = {}  # section -> the budget of its runs, where it has its own
    forced = {ov.key for ov in given if ov.target == "budget"}

    def own_budget(section: str, table: Mapping[str, Any]) -> dict[str, Any]:
        """``table`` without its ``budget`` table, which is checked and kept in ``own_budgets``."""
        if "budget" not in table:
            return dict(table)
        own = _table(table["budget"], f"{section}.budget", source)
        for key, value in own.items():
            if key in budget_types and isinstance(value, list) and not is_sequence_type(budget_types[key][0]):
                raise ConfigError(f"{source}: key '{section}.budget.{key}': a budget cannot be swept; give one value, "
                                  f"or one [variants.<label>.budget] table per value")
        check_settings(Budget, own, source=source, section=f"{section}.budget")  # names a bad key as given
        overridden = {k: budget_raw[k] for k in forced if k in budget_raw}  # the command line's, for every label
        own_budgets[section] = check_settings(Budget, {**budget_raw, **own, **overridden}, source=source,
                                              section=f"{section}.budget")
        return {k: v for k, v in table.items() if k != "budget"}

    methods_now = {name: own_budget(f"methods.{name}", table)
                   for name, table in _tables_of(raw, "methods", source).items()}
    if exp.methods == "all":
        names = list(configs)
    elif exp.methods is not None:
        names = list(exp.methods)
        for name in names:
            _known_method(name, configs, src("experiment", "methods"), "experiment.methods")
        for name in file_methods:
            if name not in names:
                raise ConfigError(f"{source}: key 'methods.{name}': settings for a method that experiment.methods does "
                                  f"not list ({', '.join(names) or 'none'}); add {name!r} to it or remove the table")
    elif file_methods:
        names = list(file_methods)
    else:
        names = [] if variants else list(configs)
    runs: list[Run] = []
    made_by: dict[str, str] = {}  # label -> the table it comes from
    for name in names:
        section = f"methods.{name}"
        _add_runs(runs, made_by, expand(name, name, configs[name], methods_now.get(name, {}), source=source,
                                        section=section, origin=origin), section, source)
    variants_now = _tables_of(raw, "variants", source)
    for label, table in variants_now.items():
        section = f"variants.{label}"
        rest = {k: v for k, v in own_budget(section, table).items() if k != "method"}
        _add_runs(runs, made_by, expand(label, table["method"], configs[table["method"]], rest, source=source,
                                        section=section, origin=origin), section, source)

    if select is not None:
        runs = _select(runs, made_by, select, select_source, configs, methods_now, source, origin)
    used = {made_by[r.label] for r in runs}
    for ov in given:
        section = _override_target(ov, configs, variants)[0]
        if section.startswith(("methods.", "variants.")) and section not in used:
            listed = ", ".join(dict.fromkeys(r.label for r in runs)) or "none"
            raise ConfigError(f"{ov.text}: no run of this experiment uses [{section}] (its runs: {listed}); "
                              f"add the method with --methods {ov.target}, or set a label that runs")
    if not runs:
        raise ConfigError(f"{source}: the experiment runs nothing: list methods in experiment.methods, or give "
                          f"[methods.<name>] or [variants.<label>] tables")
    budgets = {r.label: own_budgets[made_by[r.label]] for r in runs if made_by[r.label] in own_budgets}
    if exp.reward_mode == "geodesic":  # before any run starts: the mode is not defined on every task
        from safectrl.tasks.geodesic import check_tasks

        check_tasks([task_files.load(name) for name in tasks], source)
    return Experiment(exp.name or default_name, tasks, seeds, budget, tuple(runs), exp.embodiment, exp.reward_mode,
                      source, exp.description, budgets)


# ---------------------------------------------------------------------------------------------
# Checks


def _known_method(name: str, configs: Mapping[str, Any], source: str, key: str) -> None:
    if name not in configs:
        near = closest(name, list(configs))
        raise ConfigError(f"{source}: key '{key}': unknown method {name!r}" + (f"; did you mean {near!r}?" if near else "")
                          + f" (methods: {', '.join(configs)})")


def _check_label(label: str, configs: Mapping[str, Any], source: str) -> None:
    key = f"variants.{label}"
    if not _LABEL.fullmatch(label):
        raise ConfigError(f"{source}: key '{key}': a label is a folder name: letters, digits, '_', '.' and '-', "
                          f"starting with a letter or digit")
    if label in configs:
        raise ConfigError(f"{source}: key '{key}': the label {label!r} is a method's name; a variant needs its own "
                          f"label (for example '{label}_2'), or give the method's settings in [methods.{label}]")
    if label in SECTIONS:
        raise ConfigError(f"{source}: key '{key}': {label!r} is reserved (a table's name); choose another label")


def _relative_task(task: Any, folder: Path) -> Any:
    if isinstance(task, str) and (task.endswith(".toml") or "/" in task) and not Path(task).is_absolute():
        candidate = folder / task
        if candidate.is_file():
            return str(candidate)
    return task


def _check_tasks(exp: ExperimentTable, source: str, embodiment_source: str) -> tuple[str, ...]:
    names = list(exp.tasks) or task_files.builtin_names()
    if len(set(names)) != len(names):
        twice = sorted({t for t in names if names.count(t) > 1})
        raise ConfigError(f"{source}: key 'experiment.tasks': {', '.join(twice)} listed twice")
    for name in names:
        try:
            spec = task_files.load(name)
        except SafeCtrlError as exc:
            raise ConfigError(f"{source}: key 'experiment.tasks': {exc}") from None
        if exp.embodiment is not None and exp.embodiment not in spec.embodiments:
            raise ConfigError(f"{embodiment_source}: key 'experiment.embodiment': task {name!r} does not declare "
                              f"embodiment {exp.embodiment!r} (it declares {', '.join(spec.embodiments)}); choose one "
                              f"every task declares, or leave it out (each task's own)")
    return tuple(names)


def _check_seeds(seeds: int | tuple[int, ...], source: str) -> tuple[int, ...]:
    if isinstance(seeds, int):
        if seeds < 1 or seeds > MAX_SEEDS:
            what = "is no seeds" if seeds < 1 else "is too many"
            raise ConfigError(f"{source}: key 'experiment.seeds': a count of {seeds} {what}; expected a count "
                              f"1 <= count <= {MAX_SEEDS:,} or a list such as [0]")
        return tuple(range(seeds))
    if not seeds:
        raise ConfigError(f"{source}: key 'experiment.seeds': an empty list is no seeds; expected at least one")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{source}: key 'experiment.seeds': a seed is listed twice in {list(seeds)}")
    return tuple(seeds)


def _override_target(ov: Override, configs: Mapping[str, Any], variants: Mapping[str, Any]) -> tuple[str, Any]:
    """The table an override writes into, and the config class that validates it."""
    if ov.target == "budget":
        return "budget", Budget
    if ov.target == "experiment":
        return "experiment", ExperimentTable
    if ov.target in variants:
        if ov.key == "method":
            raise ConfigError(f"{ov.text}: a variant's method is fixed by its file; set another key, or write a "
                              f"new variant")
        return f"variants.{ov.target}", configs[variants[ov.target]["method"]]
    if ov.target in configs:
        return f"methods.{ov.target}", configs[ov.target]
    valid = ["budget", "experiment", *configs, *variants]
    near = closest(ov.target, valid)
    raise ConfigError(f"{ov.text}: unknown method or variant {ov.target!r}" + (f"; did you mean {near!r}?" if near else "")
                      + f" (valid: {', '.join(valid)})")


# ---------------------------------------------------------------------------------------------
# Labels


def _add_runs(runs: list[Run], made_by: dict[str, str], new: list[Run], section: str, source: str) -> None:
    for run in new:
        if run.label in made_by:
            raise ConfigError(f"{source}: key '{section}': the label {run.label!r} is also made by [{made_by[run.label]}]; "
                              f"labels must be unique (rename one variant)")
        made_by[run.label] = section
        runs.append(run)


def _select(runs: list[Run], made_by: dict[str, str], names: Sequence[str], source: str, configs: Mapping[str, Any],
            methods_now: Mapping[str, Any], file_source: str, origin: Mapping[tuple[str, str], str]) -> list[Run]:
    """The runs named by ``names``: a label, else a method's variants, else the method added."""
    chosen: dict[str, Run] = {}
    for name in names:
        matching = [r for r in runs if r.label == name] or [r for r in runs if r.method == name]
        if not matching and name in configs:
            section = f"methods.{name}"
            matching = expand(name, name, configs[name], methods_now.get(name, {}), source=file_source,
                              section=section, origin=origin)
            for run in matching:
                if run.label in made_by and made_by[run.label] != section:
                    raise ConfigError(f"{source} {name}: the label {run.label!r} is also made by [{made_by[run.label]}]")
                made_by[run.label] = section
        if not matching:
            valid = list(dict.fromkeys([r.label for r in runs] + list(configs)))
            near = closest(name, valid)
            raise ConfigError(f"{source}: unknown method or variant {name!r}" + (f"; did you mean {near!r}?" if near else "")
                              + f" (this experiment's labels: {', '.join(r.label for r in runs)}; methods: "
                              f"{', '.join(configs)})")
        for run in matching:
            chosen.setdefault(run.label, run)
    return list(chosen.values())


# ---------------------------------------------------------------------------------------------
# The shipped profiles


def _profile(name: str) -> tuple[Budget, int]:
    path = resolve_experiment(name)
    raw = read_toml(path)
    budget = check_settings(Budget, _table(raw.get("budget"), "budget", str(path)), source=str(path), section="budget")
    exp = check_settings(ExperimentTable, raw.get("experiment"), source=str(path), section="experiment")
    return budget, len(_check_seeds(exp.seeds, str(path)))


PROFILES: dict[str, Budget] = {name: _profile(name)[0] for name in profile_names()}
"""Each shipped profile's budget: ``quick`` (every method, task and 3 seeds in minutes: it shows the
pipeline, not converged policies), ``demo`` (circumnavigation, every method and 3 seeds at budgets where the
learners learn; its guided learners' own budget is in the file, not here) and ``paper`` (the
paper's scale, 10 seeds; hours per task on 2 cores). The files are ``safectrl/experiments/profiles/<name>.toml``."""

PROFILE_SEEDS: dict[str, int] = {name: _profile(name)[1] for name in profile_names()}
"""Each shipped profile's number of seeds."""

__all__ = ["PROFILES", "PROFILES_DIR", "PROFILE_SEEDS", "Experiment", "ExperimentTable", "Run", "experiment_from_dict",
           "load_experiment", "method_configs", "profile_names", "read_toml", "resolve_experiment"]
