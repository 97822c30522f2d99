"""Combines the parts of a sharded evaluation into the report of one run.

    python -m rlattack_client.eval ... --shard 0/2 --json part-0.json   # on one machine
    python -m rlattack_client.eval ... --shard 1/2 --json part-1.json   # on another
    python -m rlattack_client.merge part-0.json part-1.json --json run.json

Every shard must be given once, complete, with the same options and cells. An episode depends only
on its env seed and on its step's request seed, so the merged rows and report are those of one
unsharded run (apart from the wall time).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Dict, List, Optional

from . import report
from ._files import write_atomic
from .eval import PART_FORMAT, Cell, add_drops, combine, row


def merge(parts: List[Dict[str, Any]]) -> Dict[str, Any]:
    """The run (rows, config, report) of all its shards' parts."""
    if not parts:
        raise ValueError("no parts to merge")
    bad = [p.get("format") for p in parts if p.get("format") != PART_FORMAT]
    if bad:
        raise ValueError(f"a part has format {bad[0]!r}; this version merges {PART_FORMAT!r}")
    first = parts[0]
    count = first["shard"][1]
    seen = set()
    for p in parts:
        i, n = p["shard"]
        if n != count:
            raise ValueError(f"parts of {count} and of {n} shards cannot be merged")
        if i in seen:
            raise ValueError(f"shard {i}/{n} is given twice")
        seen.add(i)
        if p["config"] != first["config"]:
            diff = sorted(k for k in set(p["config"]) | set(first["config"]) if p["config"].get(k) != first["config"].get(k))
            raise ValueError(f"shard {i}/{n} was run with other options ({', '.join(diff)}) than shard {first['shard'][0]}/{count}")
        if [c["cell"] for c in p["cells"]] != [c["cell"] for c in first["cells"]]:
            raise ValueError(f"shard {i}/{n} holds other rows than shard {first['shard'][0]}/{count}")
        if not p.get("complete"):
            raise ValueError(f"shard {i}/{n} did not finish (rerun it)")
    variants = {p.get("kernels") for p in parts} - {None}
    if len(variants) > 1:
        raise ValueError(f"the shards were run on servers with different kernels ({', '.join(sorted(variants))}): they round "
                         "differently, so the parts are not one run's")
    missing = sorted(set(range(count)) - seen)
    if missing:
        raise ValueError(f"shard {missing[0]}/{count} is missing")
    cfg = first["config"]
    args = argparse.Namespace(**cfg)
    n = cfg["episodes"] * cfg["seeds"]
    rows = []
    for j, c in enumerate(first["cells"]):
        values = combine([p["cells"][j]["values"] for p in parts])
        if values["ks"] != list(range(n)):
            raise ValueError(f"row {c['cell'][0]} does not have each of its {n} episodes exactly once across the parts")
        rows.append(row(args, Cell(*c["cell"]), values))
        add_drops(rows)
    rep = report.build({"rows": rows, "config": cfg})
    # Each episode's cells all ran in one shard, so its pairs are one machine's even when the shards
    # ran on several; the distinct platforms are recorded.
    platforms: List[Dict[str, Any]] = []
    for p in parts:
        if p.get("platform") is not None and p["platform"] not in platforms:
            platforms.append(p["platform"])
    return {"rows": rep["rows"], "config": cfg, "kernels": next(iter(variants), None), "platforms": platforms,
            **{k: v for k, v in rep.items() if k not in ("rows", "config")}}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m rlattack_client.merge", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("parts", nargs="+", help="the --json files of python -m rlattack_client.eval --shard I/N")
    ap.add_argument("--json", metavar="FILE", help="write the merged run (rows, per-episode values, report) to FILE")
    return ap


def main(argv: Optional[List[str]] = None) -> int:
    args = parser().parse_args(argv)
    t0 = time.monotonic()
    try:
        parts = []
        for path in args.parts:
            with open(path) as f:
                parts.append(json.load(f))
        run = merge(parts)
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    run["wall_s"] = max(p.get("wall_s", 0.0) for p in parts)
    run["merge_s"] = time.monotonic() - t0
    run["complete"] = True
    if args.json:
        write_atomic(args.json, run)
    sys.stdout.write(report.markdown(run))
    return 0


if __name__ == "__main__":
    sys.exit(main())
