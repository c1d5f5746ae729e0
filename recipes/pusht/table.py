"""Merge the results of several runs into one table (the paper's layout): the main run's rows, plus
the ``AWP`` row of each ablation run under its own label.

    python recipes/pusht/table.py small "small_no_wm=w/o world model supervision" \
        "small_concat=fusion: concat" "small_xattn=fusion: cross-attention" --out small_table

reads ``results/pusht/<run>.json`` (written by ``main.py name=<run> ...``) and writes
``results/pusht/small_table.md|json``. ``run:method=label`` takes another row than ``AWP`` (e.g.
``main:random=random``); with the same label as a row of the main run it adds that row's cells in
other domains (an evaluation split over processes, e.g. ``small_lc:AWP(ol)=AWP(ol)``). Every run
must have used the same evaluation seeds, and no cell may come twice.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from awp_rl.evaluation import SuiteRow
from awp_rl.results import CONTACT_SCORE_TEXT, load_results, results_table, write_results


def merge(results_dir: Path, main: str, ablations: list[tuple[str, str, str]]) -> tuple[list[SuiteRow], dict]:
    rows, meta = load_results(results_dir / f"{main}.json")
    seeds = {tuple(sorted(e.seed for e in r.result.episodes)) for r in rows}
    cells = {(r.method, r.domain) for r in rows}
    meta = {"runs": {main: "main"}, "main_meta": meta}
    for run, method, label in ablations:
        extra, _ = load_results(results_dir / f"{run}.json")
        picked = [r for r in extra if r.method == method]
        if not picked:
            raise ValueError(f"run {run!r} has no {method!r} row (it has: {sorted({r.method for r in extra})})")
        for r in picked:
            if tuple(sorted(e.seed for e in r.result.episodes)) not in seeds:
                raise ValueError(f"run {run!r} ({r.domain}) was evaluated on other seeds than {main!r}")
            if (label, r.domain) in cells:
                raise ValueError(f"run {run!r}: the table already has a {label!r} cell for {r.domain!r}")
            cells.add((label, r.domain))
            rows.append(SuiteRow(label, r.domain, r.result))
        meta["runs"][f"{run}:{method}"] = label
    return rows, meta


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("main", help="run name of the main AWP run (results/<recipe>/<main>.json)")
    parser.add_argument("ablations", nargs="*",
                        help="run=label (the AWP row of run <run> shown as <label>) or run:method=label")
    parser.add_argument("--results-dir", default="results/pusht")
    parser.add_argument("--out", default=None, help="output name (default <main>_table)")
    args = parser.parse_args()
    pairs = []
    for item in args.ablations:
        if "=" not in item:
            raise SystemExit(f"ablation {item!r}: expected run=label")
        run, label = item.split("=", 1)
        run, _, method = run.partition(":")
        pairs.append((run, method or "AWP", label))
    results_dir = Path(args.results_dir)
    rows, meta = merge(results_dir, args.main, pairs)
    name = args.out or f"{args.main}_table"
    paths = write_results(rows, results_dir, name=name, title=f"{results_dir.name} — {name}", meta=meta,
                          score_text=CONTACT_SCORE_TEXT if results_dir.name == "contact" else None)
    print(results_table(rows, sem=True))
    print(f"[table] {paths['md']}")


if __name__ == "__main__":
    main()
