"""Fuzzing the task loader: mutated copies of the built-in task files either load into an
environment that resets and steps, or are refused with a :class:`TaskError`, never anything else.

The mutations are seeded (the same cases every run): delete a key, change a value's type, put in
an extreme number, swap two values, add an unknown key, change a list's length, scale or negate
a number, change a string, add or remove constraints (some with a motion), and byte-level damage
(random bytes, truncation, flipped bytes). The moving built-in tasks are among the sources, so
their ``[constraints.motion]`` keys are mutated like any other. Each case is written as a TOML
file (by the small writer below) and loaded from disk, as a user's file would be.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from safectrl import tasks
from safectrl.envs.env import SafeCtrlEnv
from safectrl.errors import TaskError

BUILTIN = ("circumnavigation", "navigation", "debridement", "breathing_circumnavigation", "pulsing_debridement")
EXTREMES = [0, -0.0, 1e-300, -1, -1e-7, 1e308, -1e308, math.inf, -math.inf, math.nan, 2**63, -(2**63) - 1,
            10**30, 10**400, 0.5, 1, 3, 1e6, 1e-12, 0.999999, 1.000001]
STRINGS = ["", "ball", "box", "capsule", "sparse", "shaped", "dense", "point", "psm", "ur5", "panda", "kuka",
           "x" * 300, "über", "a/b", "../..", "\u0000", "tumour", "name with spaces", "Task_2", "periodic", "drift"]


# ---------------------------------------------------------------------------------------------
# A minimal TOML writer: every table inline (valid TOML for every value tomllib can produce)

_BARE = re.compile(r"[A-Za-z0-9_-]+")


def _key(k: str) -> str:
    return k if _BARE.fullmatch(k) else json.dumps(k, ensure_ascii=False)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=True)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(str(k))} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def dumps(doc: dict[str, Any]) -> str:
    return "".join(f"{_key(k)} = {_value(v)}\n" for k, v in doc.items())


# ---------------------------------------------------------------------------------------------
# Mutations


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path to a value (dict keys and list indices)."""
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        out.append((*prefix, k))
        out += _paths(v, (*prefix, k))
    return out


def _get(doc: Any, path: tuple) -> Any:
    for k in path:
        doc = doc[k]
    return doc


def _set(doc: Any, path: tuple, value: Any) -> None:
    _get(doc, path[:-1])[path[-1]] = value


def _random_value(rng: np.random.Generator) -> Any:
    choice = int(rng.integers(8))
    if choice == 0:
        return EXTREMES[int(rng.integers(len(EXTREMES)))]
    if choice == 1:
        return STRINGS[int(rng.integers(len(STRINGS)))]
    if choice == 2:
        return bool(rng.integers(2))
    if choice == 3:
        return [float(x) for x in rng.uniform(-2, 2, int(rng.integers(0, 5)))]
    if choice == 4:
        return {}
    if choice == 5:
        return [{"kind": "ball", "center": [0.0, 0.0], "radius": 0.1}]
    if choice == 6:
        return float(rng.normal() * 10.0 ** rng.integers(-3, 4))
    return int(rng.integers(-5, 5000))


def _mutate(doc: dict[str, Any], rng: np.random.Generator) -> tuple:
    """One seeded mutation of ``doc``; returns the path it touched."""
    paths = _paths(doc)
    path = paths[int(rng.integers(len(paths)))]
    old = _get(doc, path)
    kind = int(rng.integers(13))
    parent = _get(doc, path[:-1])
    if kind == 0:  # delete a key (or a list entry)
        del parent[path[-1]]
    elif kind == 1:  # another value, usually of another type
        _set(doc, path, _random_value(rng))
    elif kind in (2, 10) and isinstance(old, (int, float)) and not isinstance(old, bool):  # scale, negate, extreme
        factor = [-1.0, 0.0, 10.0, 0.1, 1e6, 1e-6, 2.0, 0.5, 1.5, 3.0][int(rng.integers(10))]
        _set(doc, path, old * factor if rng.integers(2) else EXTREMES[int(rng.integers(len(EXTREMES)))])
    elif kind == 3:  # swap with another value
        other = paths[int(rng.integers(len(paths)))]
        if other[: len(path)] != path and path[: len(other)] != other:
            a, b = _get(doc, path), _get(doc, other)
            _set(doc, path, b)
            _set(doc, other, a)
    elif kind == 4 and isinstance(parent, dict):  # an unknown key beside it
        parent[f"{path[-1]}_extra"] = _random_value(rng)
    elif kind == 5 and isinstance(old, list):  # longer or shorter
        if old and rng.integers(2):
            old.pop()
        else:
            old.append(old[0] if old else 0.5)
    elif kind == 6 and isinstance(old, str):
        _set(doc, path, STRINGS[int(rng.integers(len(STRINGS)))])
    elif kind == 7:  # one more constraint, possibly odd
        c = {"kind": ["ball", "box", "capsule"][int(rng.integers(3))], "name": "extra",
             "center": [float(x) for x in rng.uniform(-1, 1, doc.get("dim", 2) if isinstance(doc.get("dim"), int)
                                                      else 2)],
             "radius": float(rng.uniform(-0.05, 0.6))}
        if c["kind"] == "box":
            c["half_extents"] = [float(x) for x in rng.uniform(-0.05, 0.5, len(c["center"]))]
            del c["radius"]
        elif c["kind"] == "capsule":
            c["b"] = [float(x) for x in rng.uniform(-1, 1, len(c["center"]))]
            c["a"] = c.pop("center")
        if rng.integers(2):  # a moving one
            n = len(c.get("center", c.get("a")))
            c["motion"] = ({"kind": "periodic", "amplitude": [float(x) for x in rng.uniform(0, 0.3, n)],
                            "period": float(rng.choice([0.05, 1.0, 4.0]))} if rng.integers(2)
                           else {"kind": "drift", "max_speed": float(rng.uniform(0.0, 0.8)),
                                 "radius": float(rng.uniform(0.0, 0.3))})
        if isinstance(doc.get("constraints"), list):
            doc["constraints"].append(c)
            return ("constraints", len(doc["constraints"]) - 1, *(("motion",) if "motion" in c else ()))
    elif kind in (8, 11, 12):  # a nudged point: starts, targets and tissues moved by a little or a lot
        if isinstance(old, list) and old and all(isinstance(x, float) for x in old):
            _set(doc, path, [x + float(rng.normal() * [0.05, 0.5, 5.0][int(rng.integers(3))]) for x in old])
    else:
        _set(doc, path, _random_value(rng))
    return path


def _damage_bytes(data: bytes, rng: np.random.Generator) -> bytes:
    kind = int(rng.integers(4))
    if kind == 0:  # truncated
        return data[: int(rng.integers(len(data)))]
    if kind == 1:  # random bytes inserted
        at = int(rng.integers(len(data)))
        return data[:at] + rng.bytes(int(rng.integers(1, 16))) + data[at:]
    if kind == 2:  # flipped bytes
        out = bytearray(data)
        for _ in range(int(rng.integers(1, 6))):
            out[int(rng.integers(len(out)))] = int(rng.integers(256))
        return bytes(out)
    return rng.bytes(int(rng.integers(0, 300)))  # junk


def make_case(seed: int, folder: Path) -> tuple[Path, bool]:
    """One mutated task file (seeded), written into ``folder``, and whether a mutation touched a
    ``motion`` table (a key of one, or a constraint added with one)."""
    rng = np.random.default_rng(seed)
    name = BUILTIN[seed % len(BUILTIN)]
    source = tasks.resolve(name)
    path = folder / f"case_{seed}.toml"
    if rng.uniform() < 0.15:
        path.write_bytes(_damage_bytes(source.read_bytes(), rng))
        return path, False
    import tomllib

    doc = tomllib.loads(source.read_text())
    touched = [_mutate(doc, rng) for _ in range(int(rng.integers(1, 4)))]
    path.write_text(dumps(doc), encoding="utf-8")
    return path, any("motion" in t for t in touched)


def check_case(path: Path, seed: int) -> str:
    """Load, build, reset and step: returns 'refused' or 'ran'; anything but a TaskError propagates."""
    try:
        spec = tasks.load(path)
        declared = sorted(spec.embodiments)
        env = SafeCtrlEnv(spec, embodiment=declared[(seed // 2) % len(declared)], randomize_target=bool(seed % 2))
        obs, _ = env.reset(seed=seed)
    except TaskError as exc:
        assert str(exc), "a TaskError says what is wrong"
        return "refused"
    assert env.observation_space.contains(obs)
    rng = np.random.default_rng(seed)
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1.5, 1.5, env.dim))
        assert np.isfinite(obs).all() and math.isfinite(reward) and env.observation_space.contains(obs)
        if terminated or truncated:
            env.reset()
    env.close()
    return "ran"


def _run(seeds: range, tmp_path: Path) -> dict[str, int]:
    """How many cases were refused and how many ran, in all and among those that mutated a motion."""
    counts = {"refused": 0, "ran": 0, "motion refused": 0, "motion ran": 0}
    for seed in seeds:
        path, motion = make_case(seed, tmp_path)
        try:
            outcome = check_case(path, seed)
            counts[outcome] += 1
            if motion:
                counts[f"motion {outcome}"] += 1
        except Exception as exc:  # noqa: BLE001  (the failure to report: which case, which error)
            raise AssertionError(f"case {seed} ({path.read_bytes()[:2000]!r}) raised "
                                 f"{type(exc).__name__}: {exc}") from exc
    return counts


def test_the_writer_round_trips_the_builtin_tasks(tmp_path: Path) -> None:
    import tomllib

    for name in BUILTIN:
        doc = tomllib.loads(tasks.resolve(name).read_text())
        assert tomllib.loads(dumps(doc)) == doc
        path = tmp_path / f"{name}.toml"
        path.write_text(dumps(doc))
        assert tasks.load(path).constraints == tasks.load(name).constraints


def test_mutated_task_files_load_and_step_or_are_task_errors(tmp_path: Path) -> None:
    counts = _run(range(600), tmp_path)
    # both outcomes are exercised: most mutations break the file, some leave a valid task; so are
    # they among the mutations of a motion (a key of a moving task's, or a moving constraint added)
    assert counts["refused"] > 300 and counts["ran"] > 60, counts
    assert counts["motion refused"] > 20 and counts["motion ran"] > 5, counts


@pytest.mark.slow
def test_many_more_mutated_task_files(tmp_path: Path) -> None:
    counts = _run(range(600, 5600), tmp_path)
    assert counts["refused"] > 2500 and counts["ran"] > 500, counts
    assert counts["motion refused"] > 150 and counts["motion ran"] > 40, counts
