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

    [methods.my_filter]               # a method of your own: where it comes from, then its settings
    from = "my_pkg.filters:METHOD"    # an import path, or "entry:NAME" (an installed entry point)
    margin = 0.05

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

A ``[methods.<name>]`` table with a ``from`` key names a method of the user's own (a
:class:`~safectrl.experiments.catalogue.Method`, made with :mod:`safectrl.experiments.custom`):
it is imported and checked when the file is loaded, before anything runs, and then is a method
like the built-in ones: its settings are validated, overridden with ``--set my_filter.KEY=VALUE``
and swept, variants name it as their ``method``, and its runs record the path and its code. Its
name must not be a built-in's. A table that only says ``from`` declares the method without
running it at its defaults when ``experiment.methods`` does not list it (its variants run).

The ``quick``, ``demo`` and ``paper`` profiles are experiment files shipped in the package
(``safectrl/experiments/profiles/``); ``load_experiment("quick")`` loads one by name.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from safectrl import tasks as task_files
from safectrl.errors import ConfigError
from safectrl.experiments.catalogue import METHODS
from safectrl.experiments.experiment_tables import (
    Budgets, ExperimentTable, apply_overrides, as_table, build_runs, check_overrides_used, check_seeds, check_tables,
    check_tasks, own_methods, select_runs,
)
from safectrl.experiments.settings import Override, Run, parse_override, settings_dict
from safectrl.validation import check_settings, closest
from safectrl.experiments.spec import Budget, RunSpec

PROFILES_DIR = Path(__file__).resolve().parent / "profiles"
"""The experiment files shipped in the package (``quick.toml``, ``demo.toml``, ``paper.toml``)."""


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
    sources: Mapping[str, str] = field(default_factory=dict)
    """Where each method of the user's own comes from (``[methods.<name>] from = ...``), by name:
    its runs' :attr:`~safectrl.experiments.spec.RunSpec.method_from`."""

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
                        stage_seeds=self.seeds, method_from=self.sources.get(run.method))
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
            what = ("is a directory, not an experiment file" if path.is_dir() else
                    "is not a regular file" if path.exists() else "does not exist")
            raise ConfigError(f"experiment file '{path}' {what}; give a path to a .toml file or a profile "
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
    raw = read_toml(path)
    if not raw:
        raise ConfigError(f"{path}: the file holds no table; an experiment file names at least what it runs "
                          "([experiment] tasks, seeds and methods, or a [methods.<name>] table)")
    return experiment_from_dict(raw, source=str(path), folder=path.parent, default_name=path.stem,
                                overrides=overrides, select=select, select_source=select_source, catalogue=catalogue)


def experiment_from_dict(raw: Mapping[str, Any], *, source: str = "<dict>", folder: Path | None = None,
                         default_name: str = "experiment", overrides: Sequence[Override | str] = (),
                         select: Sequence[str] | None = None, select_source: str = "--methods",
                         catalogue: Mapping[str, Any] | None = None) -> Experiment:
    """Validate an experiment given as parsed TOML (see :func:`load_experiment`)."""
    configs = dict(catalogue) if catalogue is not None else method_configs()
    raw, sources, own = own_methods(raw, source)  # imported and checked before anything else is read
    configs.update(own)
    raw, file_methods, variants = check_tables(raw, configs, source, folder)
    given = [parse_override(o) if isinstance(o, str) else o for o in overrides]
    raw, origin = apply_overrides(raw, given, configs, variants)

    def src(section: str, key: str) -> str:
        return origin.get((section, key), source)

    exp = check_settings(ExperimentTable, raw.get("experiment"), source=source, section="experiment")
    tasks = check_tasks(exp, src("experiment", "tasks"), src("experiment", "embodiment"))
    seeds = check_seeds(exp.seeds, src("experiment", "seeds"))
    budgets = Budgets(as_table(raw.get("budget"), "budget", source), source, src,
                      forced={ov.key for ov in given if ov.target == "budget"})
    runs, made_by, methods_now = build_runs(raw, exp, configs, file_methods, variants, budgets, origin,
                                            src("experiment", "methods"), source, declared=sources)
    if select is not None:
        runs = select_runs(runs, made_by, select, select_source, configs, methods_now, source, origin)
    check_overrides_used(given, configs, variants, runs, made_by)
    if not runs:
        raise ConfigError(f"{source}: the experiment runs nothing: list methods in experiment.methods, or give "
                          f"[methods.<name>] or [variants.<label>] tables")
    own_budgets = {r.label: budgets.own[made_by[r.label]] for r in runs if made_by[r.label] in budgets.own}
    if exp.reward_mode == "geodesic":  # before any run starts: the mode is not defined on every task
        from safectrl.tasks.geodesic import check_tasks as check_geodesic_tasks

        check_geodesic_tasks([task_files.load(name) for name in tasks], source)
    used = {r.method for r in runs}
    return Experiment(exp.name or default_name, tasks, seeds, budgets.shared, tuple(runs), exp.embodiment,
                      exp.reward_mode, source, exp.description, own_budgets,
                      {name: path for name, path in sources.items() if name in used})


# ---------------------------------------------------------------------------------------------
# The shipped profiles


def _profile(name: str) -> tuple[Budget, int]:
    path = resolve_experiment(name)
    raw = read_toml(path)
    budget = check_settings(Budget, as_table(raw.get("budget"), "budget", str(path)), source=str(path),
                            section="budget")
    exp = check_settings(ExperimentTable, raw.get("experiment"), source=str(path), section="experiment")
    return budget, len(check_seeds(exp.seeds, str(path)))


PROFILES: dict[str, Budget] = {name: _profile(name)[0] for name in profile_names()}
"""Each shipped profile's budget: ``quick`` (every method, task and 3 seeds in minutes: it shows the
pipeline, not converged policies), ``demo`` (circumnavigation, every method and 3 seeds at budgets where the
learners learn; its guided learners' own budget is in the file, not here) and ``paper`` (the
paper's scale, 10 seeds; hours per task on 2 cores). The files are ``safectrl/experiments/profiles/<name>.toml``."""

PROFILE_SEEDS: dict[str, int] = {name: _profile(name)[1] for name in profile_names()}
"""Each shipped profile's number of seeds."""

__all__ = ["PROFILES", "PROFILES_DIR", "PROFILE_SEEDS", "Experiment", "ExperimentTable", "Run", "experiment_from_dict",
           "load_experiment", "method_configs", "profile_names", "read_toml", "resolve_experiment"]
