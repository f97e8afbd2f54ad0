"""hspose evaluate: run checkpoints over a test split and write the NOCS report."""

NAME = "evaluate"
HELP = "evaluate checkpoints on a test split (NOCS metrics, seeds study, outlier robustness, overlays)"


def add_arguments(parser):
    parser.add_argument("config", help="experiment YAML (its data.root and eval section are used)")
    parser.add_argument("--checkpoint", action="append", required=True,
                        help="hspose checkpoint or official model.pth; repeat to compare several side by side")
    parser.add_argument("--label", action="append", default=None, help="a name per --checkpoint for reports/plots")
    parser.add_argument("--split", default=None, help="real_test (default from config) or camera_val")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--detections", default=None, help="detection-results folder (DualPoseNet format)")
    source.add_argument("--gt-masks", action="store_true", help="use ground-truth masks instead of detections")
    parser.add_argument("--seeds", type=int, default=1, help="repeat with this many evaluation seeds (mean ± std)")
    parser.add_argument("--outlier-ratios", default=None,
                        help="comma-separated outlier ratios for the noise-resistance study, e.g. 0,0.1,0.2,0.3,0.4")
    parser.add_argument("--fixed-keep-sets", action="store_true",
                        help="also evaluate with the exported ONNX graph's fixed default pooling keep-sets")
    parser.add_argument("--visualize", type=int, default=0, metavar="N", help="render N frames with boxes")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--out", default=None, help="output folder (default: <train.out_dir>/eval)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")


def run(args) -> int:
    from pathlib import Path

    from hspose.config import load_config
    from hspose.engine.evaluate import EvaluationStudy, evaluate_checkpoints

    config = load_config(args.config, args.overrides)
    detections = None if args.gt_masks else (args.detections or config.eval.detections)
    ratios = [float(r) for r in args.outlier_ratios.split(",")] if args.outlier_ratios else None
    if ratios and any(not 0.0 <= r < 1.0 for r in ratios):
        raise ValueError(f"outlier ratios must be in [0, 1), got {ratios}")
    if args.seeds < 1:
        raise ValueError("--seeds must be at least 1")
    out = Path(args.out) if args.out else Path(config.train.out_dir) / "eval"
    from hspose.cli._outputs import check_writable_folder

    check_writable_folder(out, "--out")
    study = EvaluationStudy(split=args.split or config.eval.split, detections=detections,
                            max_frames=args.max_frames if args.max_frames is not None else config.eval.max_frames,
                            seeds=args.seeds, outlier_ratios=tuple(ratios or ()), visualize=args.visualize,
                            fixed_keep_sets=args.fixed_keep_sets)
    summary = evaluate_checkpoints(config, args.checkpoint, out, study, labels=args.label, device=args.device)
    for report in summary["reports"].values():
        print(f"report: {report}")
    return 0
