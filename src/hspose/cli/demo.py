"""hspose demo: the synthetic end-to-end job (data → prepare → train → evaluate → report)."""

NAME = "demo"
HELP = "run the synthetic demo end to end: generate data, prepare, train, evaluate, write a report"


def add_arguments(parser):
    parser.add_argument("--out", default="runs/demo", help="output folder (re-running reuses what is done)")
    parser.add_argument("--config", default=None, help="training config (default configs/synthetic_demo.yaml)")
    parser.add_argument("--train-frames", type=int, default=400)
    parser.add_argument("--test-frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0, help="data seed")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--validate", action="store_true",
                        help="hold every 5th training scene out of training, draw the learning curve on it and "
                             "score every held-out object instead of the test frames (eval/validation.md): "
                             "how recipes are chosen")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")


def run(args) -> int:
    from hspose.engine.demo import run_demo

    report = run_demo(args.out, args.config, train_frames=args.train_frames, test_frames=args.test_frames,
                      seed=args.seed, workers=args.workers, overrides=args.overrides, validate=args.validate)
    return 0 if report is not None else 130
