"""`lmuav eval DATASET`: the paper's Tables 2 and 3 beside ours, node accuracy, position errors, breakdowns."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from lmuav.errors import UserError

console = Console()


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f} %"


def print_tables(metrics: dict[str, Any], out: Console = console, title: str = "") -> None:
    """Tables 2 and 3 of the paper with our figures beside them (verification by check_ok and by accepted)."""
    from lmuav.evaluate import COUNT_NAMES, METRIC_NAMES, PAPER_COUNTS, PAPER_METRICS

    ours_c, ours_a = metrics["check_ok"], metrics["accepted"]
    for caption, first, names, paper, part, fmt in (
        ("Table 2. Summary of statistical counts", "Symbol", COUNT_NAMES, PAPER_COUNTS, "counts", str),
        ("Table 3. Evaluation metrics of the decoding pipeline", "Metric", METRIC_NAMES, PAPER_METRICS, "metrics", _pct),
    ):
        table = Table(title=f"{caption}{title}")
        table.add_column(first)
        table.add_column("Description")
        for col in ("Paper", "Ours, check_ok", "Ours, accepted"):
            table.add_column(col, justify="right")
        for key, desc in names.items():
            table.add_row(key, desc, fmt(paper[key]), fmt(ours_c[part][key]), fmt(ours_a[part][key]))
        out.print(table)


def print_details(metrics: dict[str, Any], out: Console = console, conditions: bool = True) -> None:
    pe = metrics["position_error"]["accepted"]
    med = "-" if pe["median_m"] is None else f"{100 * pe['median_m']:.2f} cm"
    p95 = "-" if pe["p95_m"] is None else f"{100 * pe['p95_m']:.2f} cm"
    out.print(
        f"node accuracy {_pct(metrics['node_accuracy'])} · accepted position error median {med}, p95 {p95}, "
        f"{pe['over_1m']} over 1 m · statuses {metrics['status_counts']} · "
        f"out of view: {metrics['out_of_view']['accepted']} accepted of {metrics['out_of_view']['n']}"
    )
    losses = Table(title="where the in-view frames end")
    losses.add_column("outcome")
    losses.add_column("frames", justify="right")
    losses.add_column("share", justify="right")
    total = sum(metrics["losses"]["frames"].values())
    for label, n in metrics["losses"]["frames"].items():
        losses.add_row(label, str(n), _pct(n / total if total else None))
    out.print(losses)
    if metrics["losses"]["wrong_symbols_by_led"]:
        out.print("wrong symbols of decoded wrong codes, by LED: " + ", ".join(f"{k}: {v}" for k, v in metrics["losses"]["wrong_symbols_by_led"].items()))
    tags = metrics["by_condition"].items() if conditions else ()
    for name, groups in (("range", metrics["by_range"]), *((f"tag {k}", v) for k, v in tags)):
        table = Table(title=f"by {name}")
        for col in ("group", "N_all", "R_valid", "Acc_seq", "Acc_pass (check_ok)", "Acc_pass (accepted)", "Acc_final (accepted)", "nodes"):
            table.add_column(col, justify="right" if col != "group" else "left")
        for group, s in groups.items():
            table.add_row(
                group,
                str(s["check_ok"]["counts"]["N_all"]),
                _pct(s["check_ok"]["metrics"]["R_valid"]),
                _pct(s["check_ok"]["metrics"]["Acc_seq"]),
                _pct(s["check_ok"]["metrics"]["Acc_pass"]),
                _pct(s["accepted"]["metrics"]["Acc_pass"]),
                _pct(s["accepted"]["metrics"]["Acc_final"]),
                _pct(s["node_accuracy"]),
            )
        out.print(table)


def run_eval(dataset: Path, results: Path | None, out_dir: Path | None) -> tuple[dict[str, Any], list[Path]]:
    from lmuav.evaluate import evaluate, load_results, load_truth, write_metrics, write_plots

    results = results or dataset / "results.jsonl"
    if not results.exists():
        raise UserError(f"{results}: no results file; run `lmuav decode {dataset}` first or pass --results")
    metrics = evaluate(load_truth(dataset / "truth.jsonl"), load_results(results))
    out_dir = out_dir or results.parent / "eval"
    written = [write_metrics(metrics, out_dir), *write_plots(metrics, out_dir)]
    return metrics, written


def eval_command(
    dataset: Annotated[Path, typer.Argument(help="LMUAV flight dataset with truth.jsonl")],
    results: Annotated[Path | None, typer.Option("--results", help="results.jsonl (default DATASET/results.jsonl)")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="folder for metrics.json and plots (default: beside the results, eval/)")] = None,
    ablation: Annotated[bool, typer.Option("--ablation", help="also print the matcher ablation (paper Table 1)")] = False,
) -> None:
    """Score decode results against truth: the paper's Tables 2 and 3, node accuracy, position errors, breakdowns."""
    if not dataset.is_dir():
        raise UserError(f"{dataset}: not a dataset folder")
    metrics, written = run_eval(dataset, results, out)
    print_tables(metrics)
    print_details(metrics)
    if ablation:
        from services.matcher.ablation import print_ablation

        print_ablation(dataset, console)
    console.print("wrote " + ", ".join(str(p) for p in written))
