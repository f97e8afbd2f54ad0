"""hspose convert-checkpoint: official HS-Pose / GPV-Pose .pth → hspose checkpoint."""

NAME = "convert-checkpoint"
HELP = "convert an official HS-Pose / GPV-Pose checkpoint (model.pth) into an hspose checkpoint"


def add_arguments(parser):
    parser.add_argument("official", help="official checkpoint (.pth with posenet_state_dict)")
    parser.add_argument("out", help="output hspose checkpoint (.pt)")
    parser.add_argument("--preset", default=None,
                        help="network preset the weights were trained with (default: E0 for HS-Pose, "
                             "A0 for GPV-Pose; use D0 for 10-neighbour HS-Pose weights)")


def run(args) -> int:
    from pathlib import Path

    import torch

    from hspose.checkpoint import _read, official_to_checkpoint, save_checkpoint
    from hspose.cli._outputs import check_writable_file

    check_writable_file(args.out, "out")
    data = _read(Path(args.official))
    checkpoint = official_to_checkpoint(data, preset=args.preset)
    payload = {k: v for k, v in checkpoint.items() if k not in ("format", "version")}
    save_checkpoint(args.out, payload)
    n = sum(v.numel() for v in checkpoint["model"].values() if torch.is_tensor(v))
    print(f"wrote {args.out}: preset {args.preset or 'default'}, {len(checkpoint['model'])} tensors, {n:,} numbers")
    return 0
