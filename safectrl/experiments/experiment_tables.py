"""An experiment file's tables, checked one by one before its runs are made (the format:
:mod:`~safectrl.experiments.experiment`): the file's shape, the command line's overrides written
into it, the budget every run shares and the labels' own, the methods and variants that make the
runs and their labels, the tasks and the seeds. Each refusal names the file (or the override)
and the key."""

from __future__ import annotations

import re
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

from safectrl import tasks as task_files
from safectrl.errors import ConfigError, SafeCtrlError
from safectrl.experiments.settings import Override, Run, apply_override, expand, is_sweep
from safectrl.validation import check_key, check_settings, check_value, closest, field_types, is_sequence_type
from safectrl.experiments.spec import Budget, MAX_SEED
from safectrl.tasks.spec import RewardMode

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
    seeds: int | tuple[int, ...] = field(default=3, metadata={"range": (0, MAX_SEED)})
    """A count N (seeds 0..N-1, 1 <= N <= 1,000,000) or a list of seeds (each 0 <= seed <= 2**32 - 1)."""
    methods: tuple[str, ...] | Literal["all"] | None = None
    """The methods to run at their ``[methods.<name>]`` settings, or ``"all"`` (the built-in ones
    and the file's own); default: those with a table, or every built-in method when the file has
    no table and no variant."""
    reward_mode: RewardMode | None = None
    """Override every task's reward mode (default: each task file's own)."""
    embodiment: Literal["point", "psm", "ur5", "panda"] | None = None
    """Run every task on this embodiment (default: each task's own); each task must declare it."""


def as_table(raw: Any, key: str, source: str) -> dict[str, Any]:
    """``raw`` (the value at ``key``) as a table: empty when absent, a ConfigError when not a table."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: key '{key}': expected a table ([{key}]), got {raw!r}")
    return raw


def tables_of(raw: dict[str, Any], key: str, source: str) -> dict[str, dict[str, Any]]:
    """The tables below ``key`` (``[methods.*]``, ``[variants.*]``), each checked to be one."""
    out = as_table(raw.get(key), key, source)
    for name, value in out.items():
        as_table(value, f"{key}.{name}", source)
    return out


# ---------------------------------------------------------------------------------------------
# The file's tables, the command line's overrides and the budgets


def own_methods(raw: Mapping[str, Any], source: str) -> tuple[dict[str, Any], dict[str, str], dict[str, Any]]:
    """The file's methods of the user's own: each ``[methods.NAME]`` table with a ``from`` key
    (``"my_pkg.filters:METHOD"`` or ``"entry:NAME"``), imported and checked here, before any other
    key is read (:func:`~safectrl.experiments.catalogue.imported`: a path that does not import, an
    object that is not a Method, a built-in's name are each a ConfigError naming the file, the key
    and the fix). Returns the file without the ``from`` keys, each such method's path and its
    settings class, by name."""
    from safectrl.experiments.catalogue import imported

    tables = tables_of(dict(raw), "methods", source)
    sources: dict[str, str] = {}
    configs: dict[str, Any] = {}
    for name, table in tables.items():
        if "from" in table:
            found = imported(name, table["from"], where=f"{source}: key 'methods.{name}.from'")
            sources[name], configs[name] = table["from"], found.method.config
    for label, table in tables_of(dict(raw), "variants", source).items():
        if "from" in table:
            raise ConfigError(f"{source}: key 'variants.{label}.from': a variant runs a method named by its 'method' "
                              "key; say where a method of your own comes from in its [methods.<name>] table")
    if not sources:
        return dict(raw), sources, configs
    methods = {name: {k: v for k, v in table.items() if k != "from"} if name in sources else table
               for name, table in tables.items()}
    return {**raw, "methods": methods}, sources, configs


def check_tables(raw: Mapping[str, Any], configs: Mapping[str, Any], source: str, folder: Path | None
                  ) -> tuple[dict[str, Any], dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """The file's shape before any value is read: known tables, ``[methods.*]`` of known methods,
    ``[variants.*]`` with a valid label and a known ``method``; the file (a copy, its task files
    made relative to ``folder``), its method tables and its variant tables."""
    raw = dict(raw)
    for key in raw:
        if key not in SECTIONS:
            near = closest(key, SECTIONS)
            raise ConfigError(f"{source}: key '{key}': unknown table" + (f"; did you mean '{near}'?" if near else "")
                              + f" (valid tables: {', '.join(SECTIONS)})")
    for key in ("experiment", "budget"):
        as_table(raw.get(key), key, source)
    if (raw.get("experiment") or {}).get("tasks") == []:
        raise ConfigError(f"{source}: key 'experiment.tasks': an empty list is no tasks; name at least one, or "
                          "leave the key out (every built-in task)")
    file_methods = tables_of(raw, "methods", source)
    for name in file_methods:
        _known_method(name, configs, source, f"methods.{name}")
    variants = tables_of(raw, "variants", source)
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
        exp_raw = dict(as_table(raw.get("experiment"), "experiment", source))
        if isinstance(exp_raw.get("tasks"), list):
            exp_raw["tasks"] = [_relative_task(t, folder) for t in exp_raw["tasks"]]
            raw["experiment"] = exp_raw
    return raw, file_methods, variants


def apply_overrides(raw: dict[str, Any], given: Sequence[Override], configs: Mapping[str, Any],
                     variants: Mapping[str, Any]) -> tuple[dict[str, Any], dict[tuple[str, str], str]]:
    """The file with the overrides written into its tables, each checked on its own first (so that
    an error names it), and where each (table, key) it set came from."""
    origin: dict[tuple[str, str], str] = {}  # (table, key) -> the override that set it
    for ov in given:
        section, cls = _override_target(ov, configs, variants)
        tp, f = check_key(cls, ov.key, source=ov.text, section=section)
        values = ov.value if section.startswith(("methods.", "variants.")) and is_sweep(tp, ov.value) else [ov.value]
        for v in values:
            check_value(tp, v, key=f"{section}.{ov.key}", source=ov.text, meta=f.metadata)
        origin[(section, ov.key)] = ov.text
        raw = apply_override(raw, ov)
    return raw, origin


class Budgets:
    """The ``[budget]`` every run shares (:attr:`shared`) and the labels' own ones (:attr:`own`,
    by the table that gives them: ``methods.<name>`` or ``variants.<label>``)."""

    def __init__(self, budget_raw: dict[str, Any], source: str, src: Callable[[str, str], str],
                 forced: set[str]) -> None:
        self.raw, self.source, self.forced = budget_raw, source, forced
        self.types = field_types(Budget)
        for key, value in budget_raw.items():
            if self._swept(key, value):
                raise ConfigError(f"{src('budget', key)}: key 'budget.{key}': the budget is shared by every run and "
                                  f"cannot be swept; sweep a method's setting, or run a second experiment with another "
                                  f"--out")
        self.shared: Budget = check_settings(Budget, budget_raw, source=source, section="budget")
        self.own: dict[str, Budget] = {}

    def _swept(self, key: str, value: Any) -> bool:
        return key in self.types and isinstance(value, list) and not is_sequence_type(self.types[key][0])

    def split_off(self, section: str, table: Mapping[str, Any]) -> dict[str, Any]:
        """``table`` without its ``budget`` table, which is checked and kept in :attr:`own`: the
        shared values, then the table's, then the command line's (which apply to every label)."""
        if "budget" not in table:
            return dict(table)
        source = self.source
        own = as_table(table["budget"], f"{section}.budget", source)
        for key, value in own.items():
            if self._swept(key, value):
                raise ConfigError(f"{source}: key '{section}.budget.{key}': a budget cannot be swept; give one value, "
                                  f"or one [variants.<label>.budget] table per value")
        check_settings(Budget, own, source=source, section=f"{section}.budget")  # names a bad key as given
        overridden = {k: self.raw[k] for k in self.forced if k in self.raw}  # the command line's, for every label
        self.own[section] = check_settings(Budget, {**self.raw, **own, **overridden}, source=source,
                                           section=f"{section}.budget")
        return {k: v for k, v in table.items() if k != "budget"}


def build_runs(raw: dict[str, Any], exp: ExperimentTable, configs: Mapping[str, Any], file_methods: Mapping[str, Any],
               variants: Mapping[str, Any], budgets: Budgets, origin: Mapping[tuple[str, str], str],
               methods_source: str, source: str, declared: Collection[str] = ()
               ) -> tuple[list[Run], dict[str, str], dict[str, dict[str, Any]]]:
    """The runs of the file's methods (:func:`_method_names`) and variants, each sweep expanded
    and each label made once; where each label comes from (``methods.<name>`` or
    ``variants.<label>``); and the methods' tables as given (without their budgets), from which
    a selected method not yet run is added."""
    methods_now = {name: budgets.split_off(f"methods.{name}", table)
                   for name, table in tables_of(raw, "methods", source).items()}
    names = _method_names(exp, configs, file_methods, variants, methods_source, source, declared)
    runs: list[Run] = []
    made_by: dict[str, str] = {}  # label -> the table it comes from
    for name in names:
        section = f"methods.{name}"
        _add_runs(runs, made_by, expand(name, name, configs[name], methods_now.get(name, {}), source=source,
                                        section=section, origin=origin), section, source)
    for label, table in tables_of(raw, "variants", source).items():
        section = f"variants.{label}"
        rest = {k: v for k, v in budgets.split_off(section, table).items() if k != "method"}
        _add_runs(runs, made_by, expand(label, table["method"], configs[table["method"]], rest, source=source,
                                        section=section, origin=origin), section, source)
    return runs, made_by, methods_now


def _method_names(exp: ExperimentTable, configs: Mapping[str, Any], file_methods: Mapping[str, Any],
                  variants: Mapping[str, Any], methods_source: str, source: str,
                  declared: Collection[str] = ()) -> list[str]:
    """The catalogue methods that run at their ``[methods.<name>]`` settings: ``experiment.methods``
    (every ``[methods.*]`` table among them, but for a method of the user's own whose table only
    says where it comes from: ``declared``, run by variants only), else those with a table, else
    every method when the file has no variant either."""
    if exp.methods == "all":
        return list(configs)
    if exp.methods is not None:
        names = list(exp.methods)
        for name in names:
            _known_method(name, configs, methods_source, "experiment.methods")
        for name in file_methods:
            if name not in names and not (name in declared and not file_methods[name]):
                raise ConfigError(f"{source}: key 'methods.{name}': settings for a method that experiment.methods does "
                                  f"not list ({', '.join(names) or 'none'}); add {name!r} to it or remove the table")
        return names
    if file_methods:
        return list(file_methods)
    return [] if variants else list(configs)


def check_overrides_used(given: Sequence[Override], configs: Mapping[str, Any], variants: Mapping[str, Any],
                          runs: Sequence[Run], made_by: Mapping[str, str]) -> None:
    """Refuse an override of a method's or variant's table that no run of the experiment reads."""
    used = {made_by[r.label] for r in runs}
    for ov in given:
        section = _override_target(ov, configs, variants)[0]
        if section.startswith(("methods.", "variants.")) and section not in used:
            listed = ", ".join(dict.fromkeys(r.label for r in runs)) or "none"
            raise ConfigError(f"{ov.text}: no run of this experiment uses [{section}] (its runs: {listed}); "
                              f"add the method with --methods {ov.target}, or set a label that runs")


# ---------------------------------------------------------------------------------------------
# Checks


def _known_method(name: str, configs: Mapping[str, Any], source: str, key: str) -> None:
    if name not in configs:
        near = closest(name, list(configs))
        raise ConfigError(f"{source}: key '{key}': unknown method {name!r}"
                          + (f"; did you mean {near!r}?" if near else "") + f" (methods: {', '.join(configs)})")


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


def check_tasks(exp: ExperimentTable, source: str, embodiment_source: str) -> tuple[str, ...]:
    """The experiment's tasks (every built-in one when it names none), each listed once, loading,
    and declaring ``experiment.embodiment`` when it is set."""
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


def check_seeds(seeds: int | tuple[int, ...], source: str) -> tuple[int, ...]:
    """``experiment.seeds`` as the seeds themselves: a count N as 0..N-1, a list of distinct seeds as given."""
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
    raise ConfigError(f"{ov.text}: unknown method or variant {ov.target!r}"
                      + (f"; did you mean {near!r}?" if near else "") + f" (valid: {', '.join(valid)})")


# ---------------------------------------------------------------------------------------------
# Labels


def _add_runs(runs: list[Run], made_by: dict[str, str], new: list[Run], section: str, source: str) -> None:
    for run in new:
        if run.label in made_by:
            raise ConfigError(f"{source}: key '{section}': the label {run.label!r} is also made by "
                              f"[{made_by[run.label]}]; labels must be unique (rename one variant)")
        made_by[run.label] = section
        runs.append(run)


def select_runs(runs: list[Run], made_by: dict[str, str], names: Sequence[str], source: str, configs: Mapping[str, Any],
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
                    raise ConfigError(f"{source} {name}: the label {run.label!r} is also made by "
                                      f"[{made_by[run.label]}]")
                made_by[run.label] = section
        if not matching:
            valid = list(dict.fromkeys([r.label for r in runs] + list(configs)))
            near = closest(name, valid)
            raise ConfigError(f"{source}: unknown method or variant {name!r}"
                              + (f"; did you mean {near!r}?" if near else "")
                              + f" (this experiment's labels: {', '.join(r.label for r in runs)}; methods: "
                              f"{', '.join(configs)})")
        for run in matching:
            chosen.setdefault(run.label, run)
    return list(chosen.values())


