r"""The result store of a sweep: each finished group written once, atomically, as one file of rows.

A group's file holds its members (point and controller), each member's swept values and metrics
entry (what ``points.csv``, the tables and a study are derived from) and the group's timing record.
A file is written through a temporary sibling and a rename, and never rewritten: a reader sees
whole groups or none.

Two formats, chosen by the sweep file's ``store`` key (default ``json``) and kept by ``--resume``
(``resume.json`` records it). The default does not depend on what is installed: the files a sweep
writes are the same on every machine that runs it.

* ``parquet`` (``groups/<k>.parquet``): columnar, readable as one dataset without loading the
  sweep -- ``pandas.read_parquet(RUN_DIR / "groups")`` or DuckDB's
  ``SELECT ... FROM 'RUN_DIR/groups/*.parquet'``. It needs pyarrow, an optional extra
  (``pip install -e '.[store]'``); the core installs without it.
  One row per member: ``group``, ``point``, ``controller``, one column per swept key (each value
  as JSON text, so that a column has one type whatever the values), ``status`` and ``metrics``
  (the metrics entry as JSON text); the timing record is the file's metadata.
* ``json`` (``groups/<k>.json``): one JSON document per group, ``{"members", "values", "timing",
  "metrics"}``, needing nothing beyond the core.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..errors import ConfigError, OutputError
from .rundir import atomic_write_text

__all__ = ["FORMATS", "INSTALL", "GroupStore", "check_format"]

FORMATS = ("parquet", "json")
#: The command that installs the store's extra.
INSTALL = "pip install -e '.[store]'"


def _pyarrow():
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError:
        return None
    return pyarrow


def check_format(fmt: str) -> str:
    """``fmt`` if this machine can write it.

    Raises
    ------
    ConfigError
        Naming ``store`` for an unknown format, or ``parquet`` without pyarrow (with the install
        command).
    """
    if fmt not in FORMATS:
        raise ConfigError(f"store: expected one of {FORMATS}, got {fmt!r}", key="store")
    if fmt == "parquet" and _pyarrow() is None:
        raise ConfigError(
            f"store: parquet needs pyarrow, which is not installed; install the extra with {INSTALL} "
            "(or use store: json)",
            key="store",
        )
    return fmt


class GroupStore:
    """The finished groups of one sweep in ``run_dir/groups`` (module docstring).

    Parameters
    ----------
    run_dir: the sweep's run directory.
    keys: the swept keys (the values' columns).
    fmt: ``"json"`` or ``"parquet"`` (:func:`check_format`).
    """

    def __init__(self, run_dir: Path, keys: list[str], fmt: str = "json"):
        self.dir, self.keys, self.format = Path(run_dir) / "groups", list(keys), check_format(fmt)

    def path(self, gi: int) -> Path:
        """The file of group ``gi`` (0-based; files count from 1)."""
        return self.dir / f"{gi + 1:06d}.{self.format}"

    def written(self, gi: int) -> bool:
        return self.path(gi).is_file()

    def write(self, gi: int, members: list, values: list[dict], timing: dict, metrics: list[dict]) -> None:
        """Write group ``gi``: ``members`` ``[point, controller]``, each one's swept ``values`` and
        ``metrics`` entry, and the group's ``timing`` record.

        Raises
        ------
        OutputError
            When the file cannot be written (no temporary is left behind).
        """
        self.dir.mkdir(exist_ok=True)
        if self.format == "json":
            doc = {"members": members, "values": values, "timing": timing, "metrics": metrics}
            atomic_write_text(self.path(gi), json.dumps(doc, default=float))
            return
        cols = {
            "group": [gi + 1] * len(members),
            "point": [int(m[0]) for m in members],
            "controller": [str(m[1]) for m in members],
            **{k: [json.dumps(v.get(k)) for v in values] for k in self.keys},
            "status": [str(m.get("status")) for m in metrics],
            "metrics": [json.dumps(m, default=float) for m in metrics],
        }
        pa = _pyarrow()
        table = pa.table(cols).replace_schema_metadata({"timing": json.dumps(timing, default=float)})
        path = self.path(gi)
        tmp = path.with_name(path.name + ".tmp")
        try:
            pa.parquet.write_table(table, tmp)
            os.replace(tmp, path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise OutputError(f"could not write {path}: {exc.strerror or exc}") from None
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def read(self, gi: int) -> dict | None:
        """Group ``gi`` as ``{"members", "values", "timing", "metrics"}``, or ``None`` when it has no
        file or one that cannot be read whole (it is then solved again)."""
        path = self.path(gi)
        if not path.is_file():
            return None
        try:
            if self.format == "json":
                data = json.loads(path.read_text())
                if not isinstance(data, dict) or not isinstance(data.get("metrics"), list):
                    return None
                return {k: data.get(k) for k in ("members", "values", "timing", "metrics")}
            pa = _pyarrow()
            table = pa.parquet.ParquetFile(path).read()
            cols = table.to_pydict()
            timing = json.loads(table.schema.metadata[b"timing"])
            n = len(cols["point"])
            return {
                "members": [[cols["point"][i], cols["controller"][i]] for i in range(n)],
                "values": [{k: json.loads(cols[k][i]) for k in self.keys} for i in range(n)],
                "timing": timing,
                "metrics": [json.loads(m) for m in cols["metrics"]],
            }
        except Exception:  # damaged, truncated, another version's: solve it again
            return None
