"""CSV tables of goals and results: strict reading with errors that name the line and column."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from trajgen.errors import InputFileError
from trajgen.fileio import atomic_writer
from trajgen.limits import GOAL_COLUMNS, MIN_GOAL_COLUMNS

REQUIRED_GOAL_COLUMNS = GOAL_COLUMNS[:MIN_GOAL_COLUMNS]


def read_goals_csv(path: str | os.PathLike[str]) -> np.ndarray:
    """Read goals from a CSV file with a header row `x,y,theta[,kappa0,kappa_f]` (any order).

    Args:
      path: the file.
    Returns:
      `(n, 5)` float64 goals; missing kappa0 / kappa_f columns are 0.
    Raises:
      InputFileError: unreadable or empty file, missing, unknown or repeated columns, a row with the
        wrong number of fields, or a value that is not a finite number. The message names the
        file, the line (1 = header) and the column.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as handle:
            lines = list(csv.reader(handle))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputFileError(f"{path}: cannot read goals: {exc}", field="path") from exc
    if not lines or not any(cell.strip() for cell in lines[0]):
        raise InputFileError(f"{path}: empty file; expected a header row {','.join(GOAL_COLUMNS)}",
                             field="header")
    header = [cell.strip() for cell in lines[0]]
    column_index = _goal_column_index(path, header)
    rows = []
    for line_no, cells in enumerate(lines[1:], start=2):
        if not any(cell.strip() for cell in cells):
            continue  # blank line
        if len(cells) != len(header):
            raise InputFileError(
                f"{path}: line {line_no}: expected {len(header)} fields ({','.join(header)}), "
                f"got {len(cells)}", field=f"line {line_no}")
        row = [0.0] * len(GOAL_COLUMNS)
        for name, col in column_index.items():
            row[GOAL_COLUMNS.index(name)] = _parse_number(path, line_no, name, cells[col])
        rows.append(row)
    if not rows:
        raise InputFileError(f"{path}: no goal rows after the header", field="rows")
    return np.asarray(rows, dtype=np.float64)


def _goal_column_index(path: Path, header: list[str]) -> dict[str, int]:
    seen: dict[str, int] = {}
    for col, name in enumerate(header):
        if name not in GOAL_COLUMNS:
            raise InputFileError(
                f"{path}: line 1: unknown column {name!r}; expected {','.join(GOAL_COLUMNS)}",
                field=name)
        if name in seen:
            raise InputFileError(f"{path}: line 1: column {name!r} appears twice", field=name)
        seen[name] = col
    missing = [name for name in REQUIRED_GOAL_COLUMNS if name not in seen]
    if missing:
        raise InputFileError(f"{path}: line 1: missing column(s) {','.join(missing)}",
                             field=missing[0])
    return seen


def _parse_number(path: Path, line_no: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputFileError(f"{path}: line {line_no}, column {column}: {text.strip()!r} is not a number",
                             field=column) from None
    if not math.isfinite(value):
        raise InputFileError(
            f"{path}: line {line_no}, column {column}: {text.strip()!r} is not a finite number",
            field=column)
    return value


def write_csv_atomic(path: str | os.PathLike[str], header: Sequence[str],
                     rows: Iterable[Sequence[object]]) -> None:
    """Write a CSV file so that it appears whole or not at all (temp file, then rename).

    Floats are written with `repr` precision so that a round trip is exact.
    """
    with atomic_writer(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for row in rows:
            writer.writerow([_format(v) for v in row])


def _format(value: object) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return str(value)
