"""hspose export: the inference graph as ONNX, checked in onnxruntime before it is written."""

NAME = "export"
HELP = "export the inference graph (N points, dynamic batch) to ONNX, checked against PyTorch"


def add_arguments(parser):
    parser.add_argument("--checkpoint", required=True, help="hspose checkpoint or official HS-Pose model.pth")
    parser.add_argument("--format", default="onnx", choices=["onnx"], help="export format (onnx)")
    parser.add_argument("--out", required=True, help="output file (model.onnx)")
    parser.add_argument("--num-points", type=int, default=1028, help="points per object (default 1028)")
    parser.add_argument("--atol", type=float, default=None,
                        help="largest |ONNX - PyTorch| accepted on rotation, translation and size (default 1e-4 for "
                             "position-only receptive fields, 1e-3 for feature-space kNN, see hspose.export)")
    parser.add_argument("--check-batches", type=int, nargs="+", default=[1, 8], help="batch sizes checked (1 8)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the check clouds and keep-sets")


def run(args) -> int:
    from hspose.checkpoint import load_model
    from hspose.cli._outputs import check_writable_file
    from hspose.export import export_onnx
    from hspose.extras import require

    check_writable_file(args.out, "--out")  # before the half minute of tracing and checking
    for module in ("onnx", "onnxruntime", "onnxscript"):
        require(module, "export", "hspose export")
    model = load_model(args.checkpoint)
    report = export_onnx(model, args.out, num_points=args.num_points, check_batches=tuple(args.check_batches),
                         atol=args.atol, seed=args.seed)
    print(f"{'case':<16} {'rotation':>10} {'translation':>12} {'size':>10}   (max |onnxruntime - PyTorch|)")
    for check in report["checks"]:
        print(f"{check['case']:<16} {check['rotation']:10.2e} {check['translation']:12.2e} {check['size']:10.2e}")
    print(f"wrote {args.out} (tolerance {report['atol']:g})")
    return 0
