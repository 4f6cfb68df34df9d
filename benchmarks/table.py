"""The benchmarks' shared performance table: rows, the machine's name, markdown, JSON.

Every benchmark in this folder, given ``--json PATH``, writes
``{'rows': [...], 'details': {...}}`` there: each row a dict of strings with
exactly the keys ``COLUMNS`` (what is measured with its setting, our number
with its unit, the named baseline with its number, the ratio as the
benchmark prints it, the machine), the details whatever else the benchmark
measured. ``benchmarks/run_all.py`` joins the rows of all of them into one
table.

The benchmarks run as scripts (``python benchmarks/<name>.py``), whose
folder is on ``sys.path``: they ``import table``.
"""

from __future__ import annotations

import json
import os

from gesture_jax import precision

COLUMNS = ('figure', 'ours', 'baseline', 'ratio', 'machine')


def row(figure: str, ours: str, baseline: str, ratio: str, machine: str) -> dict:
  """One row of the table (all strings)."""
  return {'figure': figure, 'ours': ours, 'baseline': baseline, 'ratio': ratio, 'machine': machine}


def cpu() -> str:
  """The CPU's model and core count, e.g. 'AMD EPYC (2 cores)'."""
  return f'{precision.cpu_model()} ({os.cpu_count()} cores)'


def machine() -> str:
  """``cpu()``, plus JAX's backend and devices where that is not the CPU.

  E.g. 'AMD EPYC (2 cores)', or 'AMD EPYC (16 cores) + gpu: NVIDIA H100 80GB
  HBM3'. Initializes JAX's backend.
  """
  import jax
  backend = jax.default_backend()
  if backend == 'cpu':
    return cpu()
  count = jax.device_count()
  kind = jax.devices()[0].device_kind
  return f"{cpu()} + {backend}: {f'{count} x ' if count > 1 else ''}{kind}"


def markdown(rows: list[dict]) -> str:
  """The rows as a GitHub markdown table."""
  lines = ['| ' + ' | '.join(COLUMNS) + ' |', '|' + '---|' * len(COLUMNS)]
  lines += ['| ' + ' | '.join(str(r[c]) for c in COLUMNS) + ' |' for r in rows]
  return '\n'.join(lines)


def write_json(path: str, rows: list[dict], details: dict | None = None) -> None:
  """Writes ``{'rows': rows, 'details': details}`` to ``path`` (what is not JSON as str)."""
  with open(path, 'w') as f:
    json.dump({'rows': rows, 'details': details or {}}, f, indent=2, default=str)
