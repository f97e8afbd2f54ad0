"""The synthetic benchmark study: the paper's ablation rows, outlier robustness and neighbour counts.

    python benchmarks/study_synthetic.py [--out runs/study] [--steps 1500] [--rows A0 B0 B1 B2 D0 E0 K5 K10 K20 K40]

1. one synthetic dataset (``hspose synth`` + ``hspose prepare``), the same for every row;
2. every row trained with configs/study_synthetic.yaml (or ``--config``), only the model changing (same data,
   budget and seed);
3. every row evaluated with several evaluation seeds (mean ± std) on the held-out test split with
   the generator's imperfect detections;
4. the outlier-ratio sweep (background points mixed into every input cloud) for A0 and D0;
5. the neighbour-number study: inference speed of the full-size network for RF-F = ORL = k, and
   its accuracy columns from the rows ``K<k>`` (D0 with RF-F = ORL = k, trained like every row);
6. ``docs/results-synthetic.md`` with the tables, the robustness plot, wall times and commands.

Every stage is resumable (training resumes, finished rows are skipped); run it in the background
with its log in a file: ``nohup python benchmarks/study_synthetic.py > runs/study.log 2>&1 &``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from hspose.checkpoint import load_model  # noqa: E402
from hspose.config import load_config, model_config  # noqa: E402
from hspose.engine.evaluate import evaluate_model, summarize_seeds  # noqa: E402
from hspose.engine.train import latest_checkpoint, train  # noqa: E402
from hspose.evaluation.plots import plot_metric_vs_outlier_ratio  # noqa: E402
from hspose.fileio import atomic_write_json, atomic_write_text  # noqa: E402
from hspose.model.hspose import HSPose, HSPoseConfig  # noqa: E402
from hspose.prepare import prepare  # noqa: E402
from hspose.synth import generate_dataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
METRICS = ("IoU25", "IoU50", "IoU75", "5°2cm", "5°5cm", "10°2cm", "10°5cm", "2cm", "5°")
# HS-Pose paper, Table 4 (REAL275 ablation), same columns as METRICS, and FPS on an RTX 3090.
PAPER = {
    "A0": (84.2, 83.0, 64.4, 32.0, 42.9, 55.0, 73.3, 69.7, 44.7, 69),
    "B0": (84.2, 82.2, 73.1, 36.4, 45.1, 62.2, 76.7, 75.6, 47.4, 66),
    "B1": (84.2, 82.8, 67.7, 38.9, 52.3, 62.1, 81.8, 71.7, 56.1, 65),
    "B2": (84.1, 82.0, 72.0, 42.7, 53.7, 63.4, 79.2, 75.7, 57.0, 64),
    "C0": (84.1, 81.7, 73.4, 43.7, 54.8, 65.7, 81.6, 75.7, 58.5, 62),
    "C1": (84.2, 81.7, 74.8, 44.3, 54.5, 66.9, 81.8, 77.3, 58.1, 62),
    "D0": (84.2, 82.1, 74.7, 46.5, 55.2, 68.6, 82.7, 78.2, 58.2, 50),
    "E0": (84.3, 82.8, 75.3, 46.2, 56.1, 68.9, 84.1, 77.8, 59.1, 38),
}
ROW_NAMES = {"A0": "GPV-Pose (baseline)", "B0": "A0 + STE", "B1": "A0 + RF-F", "B2": "A0 + STE + RF-F",
             "C0": "B2 + average-pool context", "C1": "B2 + max-pool context", "D0": "B2 + ORL (full, k=10)",
             "E0": "D0 with k=20"}
# The neighbour rows: D0 with RF-F = ORL = k (supplementary, "change the neighbour number simultaneously").
NEIGHBOR_ROWS = {f"K{k}": k for k in (3, 5, 10, 20, 30, 40)}
ROW_NAMES.update({row: f"D0 with RF-F = ORL = {k}" for row, k in NEIGHBOR_ROWS.items()})
# Its table: 5°2cm, 5°5cm, IoU75 and FPS (RTX 3090) for k = 3, 5, 10, 20, 30, 40.
PAPER_NEIGHBORS = {3: (39.0, 47.6, 73.1, 64), 5: (41.7, 52.8, 72.7, 59), 10: (46.5, 55.2, 74.7, 50),
                   20: (46.2, 56.1, 75.3, 38), 30: (46.4, 56.6, 75.2, 30), 40: (39.6, 55.8, 70.3, 26)}
NEIGHBOR_METRICS = ("5°2cm", "5°5cm", "IoU75")


def direction_cell(ours: float, noise: float, paper: float) -> str:
    """One cell of the direction table: ``=`` same sign as the paper's change, ``≠`` opposite,
    ``·`` where either change is nothing (ours within one standard deviation, or the paper's 0)."""
    if paper == 0 or not abs(ours) > noise:  # "not >": a NaN (no detections scored) is no change either
        return "·"
    return "=" if (ours > 0) == (paper > 0) else "≠"


def stage(name):
    print(f"\n=== {name} === {time.strftime('%H:%M:%S')}", flush=True)
    return time.perf_counter()


def row_model(row):
    """``model.*`` overrides of a row: an ablation preset, or D0 with RF-F = ORL = k."""
    if row in NEIGHBOR_ROWS:
        k = NEIGHBOR_ROWS[row]
        return ["model.preset=D0", f"model.num_neighbors={k}", f"model.context_neighbors={k}"]
    if row not in PAPER:
        raise ValueError(f"unknown row {row!r}; known: {', '.join([*PAPER, *NEIGHBOR_ROWS])}")
    return [f"model.preset={row}"]


def trained_as(args, rows):
    """For every row, the first row with the same network and recipe: K10 is D0 and K20 is E0 (same
    config, same seed, so the same weights), and a row trained once is evaluated once."""
    first = {}
    same = {}
    for row in rows:
        config = row_config(args, row)
        key = repr(model_config(config))
        same[row] = first.setdefault(key, row)
    return same


def run_setup(args) -> dict:
    """What the report says about the run: data, budget, rows, evaluation."""
    config = row_config(args, args.rows[0])
    return {"config": Path(args.config).name, "steps": args.steps, "rows": args.rows, "data_seed": args.data_seed,
            "train_frames": args.train_frames, "test_frames": args.test_frames,
            "frames_per_scene": args.frames_per_scene, "eval_seeds": args.eval_seeds,
            "num_points": config.data.num_points, "eval_seed": config.eval.seed, "train_seed": config.seed,
            "replicate_rows": getattr(args, "replicate_rows", [])}


def row_config(args, row, replicate: int = 0):
    """The row's experiment config; ``replicate`` > 0 is the same row trained again with the config's
    training seed + ``replicate`` (same data, budget and evaluation)."""
    folder = row if not replicate else f"{row}-seed+{replicate}"
    overrides = [*row_model(row), f"train.steps={args.steps}", f"data.root={args.out / 'data'}",
                 f"train.out_dir={args.out / 'train' / folder}",
                 f"eval.detections={args.out / 'data' / 'segmentation_results'}"]
    config = load_config(args.config, overrides)
    return load_config(args.config, [*overrides, f"seed={config.seed + replicate}"]) if replicate else config


def neighbour_speed(ks, batch, rounds=3):
    torch.set_num_threads(2)
    g = torch.Generator().manual_seed(0)
    points = torch.randn(batch, 1028, 3, generator=g) * torch.tensor([0.06, 0.1, 0.06]) + torch.tensor([0, 0, 0.8])
    category = torch.randint(0, 6, (batch,), generator=g)
    out = {}
    for k in ks:
        model = HSPose(HSPoseConfig.preset("D0", num_neighbors=k, context_neighbors=k)).eval()
        times = []
        with torch.inference_mode():
            model(points, category, generator=torch.Generator().manual_seed(0))
            for _ in range(rounds):
                start = time.perf_counter()
                model(points, category, generator=torch.Generator().manual_seed(0))
                times.append(time.perf_counter() - start)
        out[k] = batch / statistics.median(times)
    return out


def fmt(stats, row="mean"):
    return " | ".join(f"{stats[row][m][0]:.1f} ± {stats[row][m][1]:.1f}" for m in METRICS)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "study")
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "study_synthetic.yaml",
                        help="the recipe every row is trained with (only the model section changes)")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--rows", nargs="+", default=["A0", "B0", "B1", "B2", "D0", "E0", "K5", "K10", "K20", "K40"])
    parser.add_argument("--train-frames", type=int, default=400)
    parser.add_argument("--test-frames", type=int, default=60)
    parser.add_argument("--data-seed", type=int, default=7)
    parser.add_argument("--frames-per-scene", type=int, default=5,
                        help="views per tabletop layout (few, so the test split covers every category)")
    parser.add_argument("--eval-seeds", type=int, default=3)
    parser.add_argument("--outlier-rows", nargs="+", default=["A0", "D0"])
    parser.add_argument("--replicate-rows", nargs="*", default=["A0", "D0"],
                        help="rows trained a second time with the next training seed, to show how much of a "
                             "row-to-row difference training noise alone makes")
    parser.add_argument("--outlier-ratios", nargs="+", type=float, default=[0.0, 0.1, 0.2, 0.3, 0.4])
    parser.add_argument("--neighbors", nargs="+", type=int, default=[3, 5, 10, 20, 30, 40])
    parser.add_argument("--docs", type=Path, default=ROOT / "docs" / "results-synthetic.md")
    parser.add_argument("--docs-only", action="store_true",
                        help="only regenerate --docs (and the JSON beside it) from --out's study.json, or "
                             "from that JSON where --out has none; no training or evaluation")
    args = parser.parse_args(argv)
    if args.docs_only:
        source = args.out / "study.json"
        source = source if source.is_file() else args.docs.with_suffix(".json")
        data = json.loads(source.read_text())
        data.setdefault("setup", run_setup(args))  # a run from before the setup was recorded: these arguments
        atomic_write_json(args.docs.with_suffix(".json"), data, indent=2, ensure_ascii=False)
        atomic_write_text(args.docs, write_docs(data, args.docs))
        print(f"wrote {args.docs} and {args.docs.with_suffix('.json')} from {source}")
        return
    for row in args.rows:
        row_model(row)  # an unknown row is an error before hours of work
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "study.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    results["command"] = " ".join([Path(sys.executable).name, *sys.argv])
    results["setup"] = run_setup(args)
    results.setdefault("wall_s", {})

    def save():
        atomic_write_json(results_path, results, indent=2, ensure_ascii=False)

    start = stage(f"data: {args.train_frames} train + {args.test_frames} test frames, seed {args.data_seed}")
    generate_dataset(args.out / "data", args.train_frames, args.test_frames, args.data_seed, workers=2, progress=True,
                     frames_per_scene=args.frames_per_scene)
    prepare(args.out / "data", workers=2)
    results["wall_s"]["data"] = results["wall_s"].get("data") or time.perf_counter() - start
    save()

    def train_and_evaluate(config, key, label):
        """Train ``config`` to the budget (resuming), then score it with every evaluation seed; wall times
        under ``train_<key>`` and ``evaluate_<key>``."""
        last = latest_checkpoint(config.train.out_dir)
        if not (last and last.name == f"step_{args.steps:07d}.pt"):
            start = stage(f"train {label}, {args.steps} steps")
            train(config, resume=True)
            results["wall_s"][f"train_{key}"] = time.perf_counter() - start
        start = stage(f"evaluate {label} with {args.eval_seeds} seeds")
        model = load_model(latest_checkpoint(config.train.out_dir))
        summaries, speed = [], None
        for s in range(args.eval_seeds):
            run = evaluate_model(model, config, split="real_test", detections=config.eval.detections,
                                 seed=config.eval.seed + s)
            summaries.append(run["metrics"].summary())
            speed = speed or run["speed"]
        results["wall_s"][f"evaluate_{key}"] = time.perf_counter() - start
        return {"stats": summarize_seeds(summaries), "speed": speed, "train_seed": config.seed,
                "parameters": sum(p.numel() for p in model.parameters())}

    rows = results.setdefault("rows", {})
    same = trained_as(args, args.rows)
    for row in args.rows:
        if same[row] != row:
            rows[row] = {**rows[same[row]], "same_network_as": same[row]}
        elif row not in rows:
            rows[row] = train_and_evaluate(row_config(args, row), row, f"{row} ({ROW_NAMES[row]})")
        save()
    replicates = results.setdefault("replicates", {})
    for row in args.replicate_rows:
        if row not in replicates and row in rows:
            config = row_config(args, row, replicate=1)
            replicates[row] = train_and_evaluate(config, f"{row}-seed+1",
                                                 f"{row}-seed+1 ({ROW_NAMES[row]}, seed {config.seed})")
            save()

    def each_outlier_row(key, label, measure):
        """``results[key][row] = measure(model, config)`` for the outlier rows not measured yet."""
        done = results.setdefault(key, {})
        for row in args.outlier_rows:
            if row in done or row not in args.rows:
                continue
            start = stage(f"{label} {row}")
            config = row_config(args, row)
            done[row] = measure(load_model(latest_checkpoint(config.train.out_dir)), config)
            results["wall_s"][f"{key}_{row}"] = time.perf_counter() - start
            save()
        return done

    def score(model, config, **options):
        return evaluate_model(model, config, split="real_test", detections=config.eval.detections,
                              **options)["metrics"].summary()["mean"]

    outliers = each_outlier_row("outliers", f"outlier sweep {args.outlier_ratios}", lambda model, config: {
        str(r): score(model, config, outlier_ratio=r) for r in args.outlier_ratios})
    each_outlier_row("keep_sets", "fixed pooling keep-sets",
                     lambda model, config: score(model, config, fixed_keep_sets=True))
    image_dir = args.docs.parent / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    if outliers:
        plot_metric_vs_outlier_ratio({r: {float(k): v for k, v in c.items()} for r, c in outliers.items()},
                                     ["IoU50", "IoU75", "5°5cm", "10°5cm", "10°10cm", "5cm"],
                                     image_dir / "study_outlier_robustness.png")

    if "neighbors" not in results:
        start = stage(f"neighbour-number speed study: k = {args.neighbors}")
        results["neighbors"] = {str(b): {str(k): v for k, v in neighbour_speed(args.neighbors, b).items()}
                                for b in (1, 8)}
        results["wall_s"]["neighbors"] = time.perf_counter() - start
        save()
    atomic_write_json(args.docs.with_suffix(".json"), results, indent=2, ensure_ascii=False)
    atomic_write_text(args.docs, write_docs(results, args.docs))
    print(f"\nwrote {args.docs}, {args.docs.with_suffix('.json')} and {results_path}")


def paper_order_pairs(rows, metric, margin: float = 0.0):
    """Every pair of ablation rows on ``metric``: ``agree`` where the pair is ordered as in the paper,
    ``disagree`` where it is reversed, ``within_noise`` where the two rows here differ by no more than
    the larger standard deviation (or ``margin``, if larger), ``paper_tie`` where the paper has them
    equal."""
    index = METRICS.index(metric)
    names = [row for row in PAPER if row in rows and "same_network_as" not in rows[row]]
    out = {"agree": [], "disagree": [], "within_noise": [], "paper_tie": []}
    for i, first in enumerate(names):
        for second in names[i + 1:]:
            (m1, s1), (m2, s2) = rows[first]["stats"]["mean"][metric], rows[second]["stats"]["mean"][metric]
            paper = PAPER[first][index] - PAPER[second][index]
            ours = m1 - m2
            pair = (first, second) if paper > 0 or (paper == 0 and ours >= 0) else (second, first)
            if paper == 0:
                out["paper_tie"].append(pair)
            elif not abs(ours) > max(s1, s2, margin):  # NaN included
                out["within_noise"].append(pair)
            else:
                out["agree" if (ours > 0) == (paper > 0) else "disagree"].append(pair)
    return out


def ranking(values):
    """``E0 75.3 > D0 74.7 > …`` from {row: value}, best first."""
    return " > ".join(f"{row} {value:.1f}" for row, value in sorted(values.items(), key=lambda kv: -kv[1]))


ORDER_METRICS = ("IoU75", "5°2cm", "10°2cm")


def training_spread(results):
    """{"rows": [...], "by_metric": {metric: largest |mean(seed 1) − mean(seed 2)|}} over the rows that
    were trained twice, or None where none was."""
    replicates = {row: data for row, data in (results.get("replicates") or {}).items() if row in results["rows"]}
    if not replicates:
        return None
    return {"rows": list(replicates), "by_metric": {
        metric: max(abs(results["rows"][row]["stats"]["mean"][metric][0] - data["stats"]["mean"][metric][0])
                    for row, data in replicates.items()) for metric in METRICS}}
OUTLIER_METRICS = ("IoU50", "IoU75", "5°5cm", "10°5cm", "10°10cm", "5cm")


def findings(results):
    """The prose numbers of the report, every one computed here from the study's JSON."""
    rows = results["rows"]
    ablation = {row: data for row, data in rows.items() if row in PAPER}
    lines = ["## Findings (generated from the JSON)", ""]
    if ablation:
        def means(metric):
            return {row: data["stats"]["mean"][metric][0] for row, data in ablation.items()}

        low, low5, high = (min(means("10°5cm").items(), key=lambda kv: kv[1]),
                           min(means("5°5cm").items(), key=lambda kv: kv[1]),
                           max(means("10°5cm").items(), key=lambda kv: kv[1]))
        lines.append(f"**Orientation.** The lowest row on 10°5cm is {low[0]} with {low[1]:.1f}, and on 5°5cm "
                     f"{low5[0]} with {low5[1]:.1f}; the highest on 10°5cm is {high[0]} with {high[1]:.1f}.")
        lines.append("")
        spread = training_spread(results)
        lines.append("**The paper's ordering.** Every pair of ablation rows, ordered by the paper's value; a pair "
                     "counts only where its two rows here differ by more than the larger of their standard "
                     "deviations (evaluation seeds)"
                     + (", and, in the last two count columns, by more than the training-seed spread (the largest "
                        "change of that metric between the two training seeds of " + ", ".join(spread["rows"])
                        + ")" if spread else "") + ".")
        lines.append("")
        header = "| metric | ordered as in the paper | reversed | within noise here | tied in the paper |"
        if spread:
            header += " training-seed spread | as in the paper, beyond it | reversed, beyond it |"
        lines.append(header + " here, best first | paper, best first |")
        lines.append("|---|" + "---:|" * (header.count("|") - 2) + "---|---|")
        for metric in ORDER_METRICS:
            pairs = paper_order_pairs(ablation, metric)
            index = METRICS.index(metric)
            ours = means(metric)
            paper = {row: PAPER[row][index] for row in ablation}
            reversed_pairs = ", ".join(f"{a} > {b}" for a, b in pairs["disagree"]) or "none"
            cells = (f"| {metric} | {len(pairs['agree'])} | {len(pairs['disagree'])} ({reversed_pairs}) | "
                     f"{len(pairs['within_noise'])} | {len(pairs['paper_tie'])} |")
            if spread:
                beyond = paper_order_pairs(ablation, metric, margin=spread["by_metric"][metric])
                cells += (f" {spread['by_metric'][metric]:.1f} | {len(beyond['agree'])} | "
                          f"{len(beyond['disagree'])} |")
            lines.append(cells + f" {ranking(ours)} | {ranking(paper)} |")
        lines.append("")
    outliers = results.get("outliers") or {}
    if len(outliers) >= 2:
        first, second = list(outliers)[:2]
        ratios = sorted(outliers[first], key=float)
        low, high = ratios[0], ratios[-1]
        cells = []
        slower = 0
        for metric in OUTLIER_METRICS:
            kept = {}
            for row in (first, second):
                start, end = 100 * outliers[row][low][metric], 100 * outliers[row][high][metric]
                kept[row] = end / start if start > 0 else float("nan")
                cells.append(f"{metric} {row} {start:.1f} → {end:.1f}")
            slower += kept[second] > kept[first]
        lines.append(f"**Outliers.** From {100 * float(low):.0f} % to {100 * float(high):.0f} % background points: "
                     + "; ".join(cells) + f". {second} keeps a larger fraction of its clean score than {first} on "
                     f"{slower} of {len(OUTLIER_METRICS)} metrics (the paper: HS-Pose degrades more slowly than "
                     "GPV-Pose).")
        lines.append("")
    keep = results.get("keep_sets") or {}
    if keep:
        cells = []
        for row, fixed in keep.items():
            (iou, iou_std), (pose, pose_std) = (rows[row]["stats"]["mean"][m] for m in ("IoU50", "10°5cm"))
            cells.append(f"{row} IoU50 {100 * fixed['IoU50']:.1f} with the exported default keep-sets against "
                         f"{iou:.1f} ± {iou_std:.1f} with per-frame draws, 10°5cm {100 * fixed['10°5cm']:.1f} against "
                         f"{pose:.1f} ± {pose_std:.1f}")
        lines.append("**Fixed pooling keep-sets** (what an ONNX runtime fed the stored default computes, "
                     "`evaluate_model(fixed_keep_sets=True)`): " + "; ".join(cells) + ".")
        lines.append("")
    trained_k = {NEIGHBOR_ROWS[row]: data for row, data in rows.items() if row in NEIGHBOR_ROWS}
    if len(trained_k) >= 2:
        cells = []
        for metric in NEIGHBOR_METRICS:
            best = max(trained_k, key=lambda k: trained_k[k]["stats"]["mean"][metric][0])
            index = NEIGHBOR_METRICS.index(metric)
            paper_best = max((k for k in PAPER_NEIGHBORS if k in trained_k), key=lambda k: PAPER_NEIGHBORS[k][index])
            cells.append(f"{metric} peaks at k = {best} here ({trained_k[best]['stats']['mean'][metric][0]:.1f}) and "
                         f"at k = {paper_best} in the paper among the same k")
        lines.append("**Neighbour number.** " + "; ".join(cells) + ".")
        lines.append("")
    return lines


def write_docs(results, docs):
    """``docs`` (the markdown report) from the study's JSON and the hand-written notes beside it; the
    JSON is copied next to it, so ``tests/engine/test_study_synthetic.py`` can regenerate the report."""
    setup, rows = results["setup"], results["rows"]
    lines = [
        "# Synthetic benchmark study",
        "",
        "Produced by `benchmarks/study_synthetic.py` from the numbers in "
        f"[`{docs.with_suffix('.json').name}`]({docs.with_suffix('.json').name}) (a copy of its `study.json`); "
        f"regenerate this page with `--docs-only`. Command: `{results['command']}`.",
        "",
        "## Setup",
        f"- Data: `hspose synth` with seed {setup['data_seed']}: {setup['train_frames']} training frames and "
        f"{setup['test_frames']} held-out test frames ({setup['frames_per_scene']} views per tabletop layout, "
        "disjoint object instances), REAL275 intrinsics, sensor noise on; `hspose prepare` made the labels. Test "
        "inputs come from the generator's imperfect Mask R-CNN-like detections.",
        f"- Training: `{setup['config']}` for every row, only the model section changes (preset, or the "
        f"neighbour count of the K rows): the paper's architecture with narrow channels (encoder "
        f"32/32/64/64/128, heads 128/64/64), {setup['num_points']} points per cloud, the same {setup['steps']} "
        "steps of batch 8 for every row (same steps, not same wall time), the config's recipe (see its "
        "comments), the official augmentation, no dropout, BatchNorm statistics recomputed at the end "
        f"(precise BN), training seed {setup['train_seed']}, 2 CPU threads. A row with the same network as an earlier "
        "one (K10 is D0, K20 is E0) is that row's training, not a second run.",
        f"- Evaluation: NOCS metric (legacy IoU, as papers report), mean ± std over {setup['eval_seeds']} "
        "evaluation seeds (point sampling and pooling keep-sets), AP in percent.",
        "",
        "## Ablation rows",
        "",
        "| row | method | " + " | ".join(METRICS) + " |",
        "|---|---|" + "---|" * len(METRICS),
    ]
    ablation = {row: data for row, data in rows.items() if row in PAPER}
    for row, data in ablation.items():
        lines.append(f"| {row} | {ROW_NAMES[row]} | {fmt(data['stats'])} |")
    lines += ["", "The paper's REAL275 ablation (Table 4), for comparison:", "",
              "| row | " + " | ".join(METRICS) + " | FPS (RTX 3090) |", "|---|" + "---|" * (len(METRICS) + 1)]
    for row in ablation:
        lines.append(f"| {row} | " + " | ".join(str(v) for v in PAPER[row]) + " |")
    lines += ["", "### Which rows move the same way as in the paper",
              "For every row and metric: the sign of its difference to A0 here and in the paper "
              "(`=` same direction, `≠` opposite, `·` no change: here within one standard deviation, or the "
              "paper's value equal to A0's).", "",
              "| row | " + " | ".join(METRICS) + " |", "|---|" + "---|" * len(METRICS)]
    base = rows.get("A0")
    if base:
        for row, data in ablation.items():
            if row == "A0":
                continue
            cells = []
            for i, m in enumerate(METRICS):
                ours = data["stats"]["mean"][m][0] - base["stats"]["mean"][m][0]
                noise = max(data["stats"]["mean"][m][1], base["stats"]["mean"][m][1])
                cells.append(direction_cell(ours, noise, PAPER[row][i] - PAPER["A0"][i]))
            lines.append(f"| {row} | " + " | ".join(cells) + " |")
    replicates = {row: data for row, data in (results.get("replicates") or {}).items() if row in rows}
    if replicates:
        lines += ["", "### Training-seed check",
                  "The same rows trained again with the next training seed (same data, budget and evaluation "
                  f"seeds): how much a row moves from training noise alone. First training seed "
                  f"{setup.get('train_seed', '')} (the rows above).", "",
                  "| row | training seed | " + " | ".join(METRICS) + " |", "|---|---|" + "---|" * len(METRICS)]
        for row, data in replicates.items():
            lines.append(f"| {row} | {setup['train_seed']} | {fmt(rows[row]['stats'])} |")
            lines.append(f"| {row} | {data['train_seed']} | {fmt(data['stats'])} |")
    lines += [""] + findings(results)
    trained_k = {NEIGHBOR_ROWS[row]: data for row, data in rows.items() if row in NEIGHBOR_ROWS}
    if trained_k:
        lines += ["## Neighbour number (RF-F = ORL = k): accuracy", "",
                  "D0 with both neighbour counts set to k, trained and evaluated like every row above; the paper's "
                  "values (supplementary, REAL275) in brackets.", "",
                  "| k | " + " | ".join(NEIGHBOR_METRICS) + " | trained as |",
                  "|---|" + "---|" * (len(NEIGHBOR_METRICS) + 1)]
        for k, data in sorted(trained_k.items()):
            cells = [f"{data['stats']['mean'][m][0]:.1f} ± {data['stats']['mean'][m][1]:.1f} "
                     f"({PAPER_NEIGHBORS[k][i]})" for i, m in enumerate(NEIGHBOR_METRICS)]
            lines.append(f"| {k} | " + " | ".join(cells) + f" | {data.get('same_network_as', f'K{k}')} |")
    if results.get("outliers"):
        lines += ["", "## Outlier robustness", "",
                  "Background points of the detection window mixed into every input cloud at the given ratio "
                  f"(the supplementary's study), evaluation seed {setup['eval_seed']}.", "",
                  "![outlier robustness](images/study_outlier_robustness.png)", "",
                  "| row | ratio | " + " | ".join(OUTLIER_METRICS) + " |", "|---|---|" + "---|" * len(OUTLIER_METRICS)]
        for row, curve in results["outliers"].items():
            for ratio, m in curve.items():
                lines.append(f"| {row} | {float(ratio):.1f} | " + " | ".join(
                    f"{100 * m[k]:.1f}" for k in OUTLIER_METRICS) + " |")
    if results.get("neighbors"):
        ks = list(next(iter(results["neighbors"].values())))
        lines += ["", "## Neighbour number (RF-F = ORL = k): inference speed",
                  "Full-size network (1028 points, 9.7 M parameters), hspose inference path, 2 CPU threads, "
                  "objects per second (median of 3). Accuracy: the K rows above.", "",
                  "| batch | " + " | ".join(f"k={k}" for k in ks) + " |", "|---|" + "---|" * len(ks)]
        for batch, speeds in results["neighbors"].items():
            lines.append(f"| {batch} | " + " | ".join(f"{speeds[k]:.2f}" for k in ks) + " |")
    lines += ["", "## Wall times (this 2-core machine, shared)", ""]
    lines += [f"- {k}: {v / 60:.1f} min" for k, v in results["wall_s"].items()]
    lines += [f"- total: {sum(results['wall_s'].values()) / 60:.1f} min"]
    lines += ["", "## Reproduce", "", "```", "make setup",
              f".venv/bin/python benchmarks/study_synthetic.py --config configs/{setup['config']} "
              f"--steps {setup['steps']} --rows {' '.join(setup['rows'])} --train-frames {setup['train_frames']} "
              f"--test-frames {setup['test_frames']} --data-seed {setup['data_seed']} "
              f"--eval-seeds {setup['eval_seeds']}",
              "```", ""]
    notes = docs.with_suffix(".notes.md")
    if notes.is_file():
        lines += [notes.read_text()]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
