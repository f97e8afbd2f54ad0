"""hspose convert-checkpoint: official HS-Pose / GPV-Pose .pth → hspose checkpoint; or, with
``--trust``, an older file that only the full unpickler reads → a checkpoint that loads safely."""

NAME = "convert-checkpoint"
HELP = ("convert an official HS-Pose / GPV-Pose checkpoint (model.pth) into an hspose checkpoint, or (--trust) "
        "rewrite a trusted checkpoint that the safe loader refuses")


def add_arguments(parser):
    parser.add_argument("official", metavar="IN", help="official checkpoint (.pth with posenet_state_dict), or an "
                                                       "hspose checkpoint with --trust")
    parser.add_argument("out", help="output hspose checkpoint (.pt)")
    parser.add_argument("--preset", default=None,
                        help="network preset the weights were trained with (default: E0 for HS-Pose, "
                             "A0 for GPV-Pose; use D0 for 10-neighbour HS-Pose weights)")
    parser.add_argument("--trust", action="store_true",
                        help="read IN with the full unpickler, which runs any code the file names: only for a file "
                             "you trust (yours, from an older hspose); the output holds plain values only")


def run(args) -> int:
    from pathlib import Path

    import torch

    from hspose.checkpoint import (
        FORMAT,
        is_official_checkpoint,
        official_to_checkpoint,
        read_checkpoint_file,
        save_checkpoint,
        trusted_to_plain,
    )
    from hspose.cli._outputs import check_writable_file

    check_writable_file(args.out, "out")
    data = read_checkpoint_file(Path(args.official), trust=args.trust)
    if is_official_checkpoint(data):
        checkpoint = official_to_checkpoint(data, preset=args.preset)
    elif args.trust and data.get("format") == FORMAT:
        if args.preset is not None:
            raise ValueError("--preset applies to official checkpoints; an hspose checkpoint names its own")
        checkpoint = trusted_to_plain(data)
    else:
        raise ValueError(f"{args.official} is not an official HS-Pose/GPV-Pose checkpoint"
                         + ("" if args.trust else " (an hspose checkpoint is rewritten only with --trust)"))
    payload = {k: v for k, v in checkpoint.items() if k not in ("format", "version", "checksum")}
    save_checkpoint(args.out, payload)
    n = sum(v.numel() for v in checkpoint["model"].values() if torch.is_tensor(v))
    what = f"preset {args.preset or 'default'}" if is_official_checkpoint(data) else "rewritten with plain values"
    print(f"wrote {args.out}: {what}, {len(checkpoint['model'])} tensors, {n:,} numbers")
    return 0
