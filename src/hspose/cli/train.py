"""hspose train: one experiment from a YAML config (also under torchrun for several GPUs)."""

NAME = "train"
HELP = "train HS-Pose from a YAML config (torchrun --nproc_per_node=N for several GPUs/processes)"


def add_arguments(parser):
    parser.add_argument("config", help="experiment YAML (see configs/)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set train.steps=1000 --set model.preset=E0")
    parser.add_argument("--resume", nargs="?", const=True, default=None, metavar="CKPT",
                        help="resume the run in train.out_dir from its newest intact checkpoint, or from CKPT")
    parser.add_argument("--force", action="store_true",
                        help="train.out_dir holds an earlier run: move it aside (OUT.previous-<time>) and start afresh")


def run(args) -> int:
    import logging

    from hspose.config import load_config
    from hspose.engine.faults import TrainingFault
    from hspose.engine.train import train, training_threads
    from hspose.process import configure_process

    config = load_config(args.config, args.overrides)
    # The command owns its process: train.threads (else the cores left to the loader workers) and
    # heap retention; the library's train() and Trainer change neither.
    configure_process(threads=training_threads(config))
    try:
        result = train(config, resume=args.resume, force=args.force)
    except TrainingFault as fault:  # a killed worker: one line saying which and how to resume
        logging.getLogger("hspose").error("%s", fault)
        return 1
    state = "interrupted" if result["interrupted"] else "finished"
    print(f"{state} at step {result['step']} ({result['skipped_steps']} non-finite steps skipped); "
          f"checkpoints in {config.train.out_dir}/checkpoints")
    return 130 if result["interrupted"] else 0
