"""One validator and one default per setting: every algorithm config (``rl/``, ``control/``) and
every method's settings are checked by :mod:`safectrl.validation` from their field metadata, and
a setting that is passed on to an algorithm's or a filter's setting of the same name reads its
default from there, so that a copy of a default fails here."""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
import typing
from dataclasses import dataclass, field

import numpy as np
import pytest

import safectrl.control
import safectrl.rl
from safectrl.control.filters import CBFFilter
from safectrl.control.mpc import MPCConfig
from safectrl.control.safety_layer import SafetyLayer, SafetyLayerConfig
from safectrl.errors import ConfigError
from safectrl.experiments import methods
from safectrl.rl.cpo import CPOConfig
from safectrl.rl.ppo_lag import PPOLagConfig
from safectrl.rl.recovery_config import RecoveryConfig
from safectrl.rl.sac_core import RPConfig, SACConfig
from safectrl.rl.ser_core import SERConfig
from safectrl.validation import POSITIVE, Checked, check_settings, default_of, in_range, mirror_field

# ---------------------------------------------------------------------------------------------
# The validator


@dataclass(frozen=True)
class Inner(Checked):
    width: int = field(default=8, metadata=in_range(1))


@dataclass(frozen=True)
class Demo(Checked):
    tau: float = field(default=0.5, metadata=in_range(0.0, 1.0, open_lo=True))
    rate: float = field(default=0.1, metadata=POSITIVE)
    share: float = field(default=0.1, metadata=in_range(0.0, 1.0, open_hi=True))
    steps: int = field(default=1, metadata=in_range(1))
    hidden: tuple[int, ...] = field(default=(4,), metadata=in_range(1, min_items=1))
    inner: Inner = field(default_factory=Inner)
    limit: float | None = field(default=None, metadata=POSITIVE)
    flag: bool = True


@pytest.mark.parametrize(("fields", "message"), [
    (dict(tau=0.0), "Demo: key 'tau': value 0.0 is out of range; expected 0.0 < value <= 1.0"),
    (dict(tau=1.5), "Demo: key 'tau': value 1.5 is out of range; expected 0.0 < value <= 1.0"),
    (dict(rate=0.0), "Demo: key 'rate': value 0.0 is out of range; expected value > 0.0"),
    (dict(share=1.0), "Demo: key 'share': value 1.0 is out of range; expected 0.0 <= value < 1.0"),
    (dict(steps=0), "Demo: key 'steps': value 0 is out of range; expected value >= 1"),
    (dict(steps=True), "Demo: key 'steps': expected an integer, got True"),
    (dict(steps=2.0), "Demo: key 'steps': expected an integer, got 2.0 (write 2 without a decimal point"),
    (dict(hidden=()), "Demo: key 'hidden': expected at least 1 entry, got ()"),
    (dict(hidden=(4, 0)), "Demo: key 'hidden[1]': value 0 is out of range; expected value >= 1"),
    (dict(limit=-1.0), "Demo: key 'limit': value -1.0 is out of range; expected value > 0.0"),
    (dict(rate=float("nan")), "Demo: key 'rate': expected a finite number, got nan"),
    (dict(flag=1), "Demo: key 'flag': expected true or false, got 1"),
    (dict(inner="wide"), "Demo: key 'inner': expected a table, got 'wide'"),
])
def test_a_bad_field_is_a_config_error_naming_the_class_the_field_the_value_and_the_range(fields, message) -> None:
    with pytest.raises(ConfigError) as err:
        Demo(**fields)
    assert str(err.value).startswith(message), str(err.value)


def test_a_config_built_in_code_may_use_numpy_numbers_lists_and_nested_instances() -> None:
    cfg = Demo(tau=np.float32(0.25), steps=np.int64(3), hidden=[2, 3], inner=Inner(width=2), limit=2)
    assert cfg.steps == 3 and cfg.hidden == [2, 3] and cfg.inner.width == 2


def test_a_file_gets_the_same_checks_with_its_name_and_key() -> None:
    assert check_settings(Demo, {"tau": 1, "inner": {"width": 3}}, source="my.toml", section="m") == \
        Demo(tau=1.0, inner=Inner(width=3))
    with pytest.raises(ConfigError, match=r"^my\.toml: key 'm\.tau': value 0 is out of range; expected 0\.0 < value"):
        check_settings(Demo, {"tau": 0}, source="my.toml", section="m")
    with pytest.raises(ConfigError, match=r"^my\.toml: key 'm\.inner\.width': value 0 is out of range"):
        check_settings(Demo, {"inner": {"width": 0}}, source="my.toml", section="m")


def _config_classes() -> list[type]:
    found = {}
    for package in (safectrl.rl, safectrl.control):
        for info in pkgutil.iter_modules(package.__path__):
            module = importlib.import_module(f"{package.__name__}.{info.name}")
            for obj in vars(module).values():
                if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__name__.endswith("Config"):
                    found[obj.__qualname__] = obj
    return sorted(found.values(), key=lambda c: c.__name__)


def test_every_algorithm_config_is_checked_by_the_one_validator() -> None:
    classes = _config_classes()
    assert {c.__name__ for c in classes} >= {"SACConfig", "RPConfig", "PPOConfig", "PPOLagConfig", "CPOConfig",
                                            "SERConfig", "RecoveryConfig", "MPCConfig", "SafetyLayerConfig"}
    for cls in classes:
        assert issubclass(cls, Checked), f"{cls.__name__} is not checked by safectrl.validation"
        cls()  # its defaults pass its own checks
    with pytest.raises(ConfigError, match=r"^PPOLagConfig: key 'lagrange_max': value 0\.5 is out of range"):
        PPOLagConfig(lagrange_init=1.0, lagrange_max=0.5)  # the one check across fields


# ---------------------------------------------------------------------------------------------
# One default per setting

OWNERS: dict[type, tuple[type, ...]] = {
    methods.UNSettings: (SACConfig,),
    methods.RPSettings: (SACConfig, RPConfig),
    methods.PPOLagSettings: (PPOLagConfig,),
    methods.CPOSettings: (CPOConfig,),
    methods.RRLSettings: (SACConfig, RecoveryConfig),
    methods.SERSettings: (SACConfig, SERConfig),
    methods.MPCSettings: (MPCConfig,),
    methods.MPCCriticSettings: (MPCConfig,),
    methods.CBFSettings: (CBFFilter,),
    methods.SafetyLayerSettings: (SafetyLayerConfig, SafetyLayer),
}
"""Each method's settings, and the algorithm configs or filters its settings are passed on to."""

OWN_DEFAULTS = {
    ("SERSettings", "behaviour"), ("SERSettings", "init"), ("SERSettings", "pull_weight"),
    ("SERSettings", "eval_episodes"),
    ("PPOLagSettings", "cost_limit"), ("CPOSettings", "cost_limit"), ("PPOLagSettings", "lagrange_lr"),
    ("CBFSettings", "margin"),
}
"""Settings whose default differs from their algorithm's on purpose: SER's variant chosen by the
study (``SERSettings.behaviour``'s docstring), the on-policy cost limit of an episode cost that is
0 or 1 (``on_policy.COST_LIMIT``) and the multiplier's step for it, the CBF's one step of
clearance (the filter alone keeps ``h >= 0``). A ``None`` default (resolved per run) is never a copy."""


def _has_default(owner: type, name: str) -> bool:
    try:
        default_of(owner, name)
    except TypeError:
        return False
    return True


def test_every_method_settings_class_is_listed_with_what_it_configures() -> None:
    settings = {getattr(methods, n) for n in methods.__all__}
    settings = {c for c in settings if isinstance(c, type) and issubclass(c, methods.Settings)
                and c not in (methods.Settings, methods.SACSettings)}
    assert settings == set(OWNERS)


@pytest.mark.parametrize("cls", list(OWNERS), ids=lambda c: c.__name__)
def test_a_setting_of_an_algorithms_name_reads_its_default_from_there_or_differs_on_purpose(cls: type) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        source = f.metadata.get("default_from")
        if source is not None:
            owner, name = source
            assert owner in OWNERS[cls] and name == f.name, (cls.__name__, f.name, source)
            assert f.default is default_of(owner, name), f"{cls.__name__}.{f.name} is not {owner.__name__}'s default"
            if dataclasses.is_dataclass(owner) and typing.get_origin(hints[f.name]) is typing.Literal:
                assert hints[f.name] == typing.get_type_hints(owner)[name], "the choices are the owner's too"
            continue
        if f.default is None or (cls.__name__, f.name) in OWN_DEFAULTS:
            for owner in OWNERS[cls]:
                if f.default is not None and _has_default(owner, f.name):
                    assert f.default != default_of(owner, f.name), f"{cls.__name__}.{f.name} no longer differs"
            continue
        copied = [o.__name__ for o in OWNERS[cls] if _has_default(o, f.name)]
        assert not copied, (f"{cls.__name__}.{f.name} = {f.default!r} restates {copied[0]}.{f.name}: read it with "
                            f"mirror_field({copied[0]}, {f.name!r}), or list it in OWN_DEFAULTS with the reason")


def test_a_copied_default_would_fail_the_check() -> None:
    """The check above can fail: a setting that writes SAC's batch size again is caught."""
    @dataclass(frozen=True)
    class Copy(methods.Settings):
        batch_size: int = field(default=256, metadata={"range": (1, None)})

    @dataclass(frozen=True)
    class Read(methods.Settings):
        batch_size: int = mirror_field(SACConfig, "batch_size")

    OWNERS[Copy] = OWNERS[Read] = (SACConfig,)
    try:
        with pytest.raises(AssertionError, match="restates SACConfig.batch_size"):
            test_a_setting_of_an_algorithms_name_reads_its_default_from_there_or_differs_on_purpose(Copy)
        test_a_setting_of_an_algorithms_name_reads_its_default_from_there_or_differs_on_purpose(Read)
    finally:
        del OWNERS[Copy], OWNERS[Read]
    assert Read().batch_size == SACConfig().batch_size and dataclasses.fields(Read)[0].metadata["range"] == (1, None)


def test_every_numeric_setting_of_a_comparison_has_a_finite_range() -> None:
    """Every budget field and every method setting that is a number is bounded on both sides, so
    that a mistyped value (``--set mpc.horizon=100000000``) is refused before any work."""
    import typing

    from safectrl.experiments.catalogue import METHODS
    from safectrl.experiments.spec import Budget
    from safectrl.validation import field_types

    def numeric(tp: object) -> bool:
        args = typing.get_args(tp) or (tp,)
        return any(a in (int, float) or numeric(a) for a in args if a is not type(None) and a is not tp) \
            or tp in (int, float)

    open_ended = []
    for cls in (Budget, *(m.config for m in METHODS.values())):
        for name, (tp, f) in field_types(cls).items():
            if tp is bool or not numeric(tp):
                continue
            lo, hi = f.metadata.get("range", (None, None))
            if lo is None or hi is None:
                open_ended.append(f"{cls.__name__}.{name}: {f.metadata.get('range')}")
    assert not open_ended, "settings without a finite range:\n" + "\n".join(open_ended)
