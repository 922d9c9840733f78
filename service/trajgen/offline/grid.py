"""Goal grids for look-up tables: axes given as START:STOP:STEP (pi allowed), or a TOML file."""

from __future__ import annotations

import ast
import math
import operator
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trajgen.errors import InvalidRequest
from trajgen.limits import GOAL_COLUMNS

_BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv}
_UNARY = {ast.USub: operator.neg, ast.UAdd: operator.pos}
# Axis ends that land within this many steps of a grid point count as that point (0.1 in binary).
_STEP_SNAP = 1e-6


def parse_number(text: str, *, field: str) -> float:
    """A number or a small arithmetic expression of numbers and `pi` ("-pi/2", "2*pi/32").

    Parsed with `ast` and evaluated node by node (never `eval`), so nothing else can run.
    """

    def value(node: ast.AST) -> float:
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) \
                and not isinstance(node.value, bool):
            return float(node.value)
        if isinstance(node, ast.Name) and node.id == "pi":
            return math.pi
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return _BINARY[type(node.op)](value(node.left), value(node.right))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            return _UNARY[type(node.op)](value(node.operand))
        raise ValueError("only numbers, pi, + - * / are allowed")

    try:
        result = value(ast.parse(text.strip(), mode="eval").body)
    except (SyntaxError, ValueError, ZeroDivisionError) as exc:
        raise InvalidRequest(f"{field}: {text!r} is not a number ({exc})", field=field) from None
    if not math.isfinite(result):
        raise InvalidRequest(f"{field}: {text!r} is not finite", field=field)
    return result


@dataclass(frozen=True)
class Axis:
    """Equally spaced values start, start + step, ... up to stop inclusive (one value if step is 0)."""

    start: float
    stop: float
    step: float
    text: str = ""

    @property
    def count(self) -> int:
        if self.step == 0:
            return 1
        return int(math.floor((self.stop - self.start) / self.step + _STEP_SNAP)) + 1

    def values(self) -> np.ndarray:
        """`(count,)` float64; computed as start + i * step so no error accumulates."""
        return self.start + self.step * np.arange(self.count, dtype=np.float64)


def parse_axis(text: str, *, field: str) -> Axis:
    """`"VALUE"` or `"START:STOP:STEP"` -> Axis. Raises InvalidRequest naming `field`."""
    parts = text.split(":")
    if len(parts) == 1:
        v = parse_number(parts[0], field=field)
        return Axis(v, v, 0.0, text)
    if len(parts) != 3:
        raise InvalidRequest(f"{field}: {text!r} must be VALUE or START:STOP:STEP", field=field)
    start, stop, step = (parse_number(p, field=field) for p in parts)
    if step <= 0:
        raise InvalidRequest(f"{field}: step must be positive in {text!r}", field=field)
    if stop < start:
        raise InvalidRequest(f"{field}: stop must not be below start in {text!r}", field=field)
    return Axis(start, stop, step, text)


@dataclass(frozen=True)
class GoalGrid:
    """The Cartesian product of one axis per goal column, in GOAL_COLUMNS order (row-major)."""

    x: Axis
    y: Axis
    theta: Axis
    kappa0: Axis
    kappa_f: Axis

    @property
    def axes(self) -> tuple[Axis, ...]:
        return tuple(getattr(self, name) for name in GOAL_COLUMNS)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(axis.count for axis in self.axes)

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    def goals(self, start: int, stop: int) -> np.ndarray:
        """Goals with flat indices [start, stop): `(stop - start, 5)` float64."""
        index = np.unravel_index(np.arange(start, stop), self.shape)
        return np.column_stack([axis.values()[i] for axis, i in zip(self.axes, index)])

    def to_dict(self) -> dict[str, dict[str, object]]:
        return {name: {"spec": axis.text or f"{axis.start}:{axis.stop}:{axis.step}",
                       "start": axis.start, "stop": axis.stop, "step": axis.step,
                       "count": axis.count}
                for name, axis in zip(GOAL_COLUMNS, self.axes)}


# The paper's training data (Table I and DESIGN.md): 91 x 121 x 33 x 11 x 1 = 3,996,993 goals.
PAPER_GRID_SPEC = {
    "x": "1:10:0.1",
    "y": "-6:6:0.1",
    "theta": "-pi/2:pi/2:pi/32",
    "kappa0": "-1:1:0.2",
    "kappa_f": "0",
}


def grid_from_specs(specs: dict[str, str]) -> GoalGrid:
    """Build a grid from one spec string per goal column; missing columns take the paper's axis."""
    unknown = set(specs) - set(GOAL_COLUMNS)
    if unknown:
        name = sorted(unknown)[0]
        raise InvalidRequest(f"unknown grid axis {name!r}; expected {','.join(GOAL_COLUMNS)}",
                             field=name)
    merged = {**PAPER_GRID_SPEC, **{k: v for k, v in specs.items() if v is not None}}
    return GoalGrid(**{name: parse_axis(str(merged[name]), field=name) for name in GOAL_COLUMNS})


def grid_from_toml(path: str | Path) -> GoalGrid:
    """Read `[grid]` with keys x, y, theta, kappa0, kappa_f (strings or numbers) from a TOML file."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InvalidRequest(f"{path}: cannot read grid config: {exc}", field="config") from exc
    grid = data.get("grid", data)
    if not isinstance(grid, dict):
        raise InvalidRequest(f"{path}: [grid] must be a table", field="grid")
    return grid_from_specs({k: str(v) for k, v in grid.items()})


PAPER_GRID = grid_from_specs({})
