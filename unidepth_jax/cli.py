"""The `unidepth-jax` command: `predict`, `export` and `convert` (subcommands register in COMMANDS).

    unidepth-jax predict INPUT... --ckpt DIR --out DIR [--intrinsics FILE|fx,fy,cx,cy] [--batch N]
    unidepth-jax predict VIDEO|FRAMES_DIR --shared-camera [--camera-frames N] --ckpt DIR --out DIR
    unidepth-jax export --ckpt DIR --shape H,W --batch B [--with-intrinsics] OUT
    unidepth-jax convert SRC OUT [--config CONFIG] [--dtype float32|bfloat16|float16|keep]
    unidepth-jax convert --to-torch DST CKPT

Exit codes: 0 success, 1 some images failed, 2 usage error (bad arguments, bad intrinsics,
no inputs, unreadable checkpoint or config). Each subcommand is a thin layer over
`unidepth_jax.predict`, `unidepth_jax.export` and `unidepth_jax.convert` (whose
`python -m unidepth_jax.convert` runs `convert` here); heavy imports happen only when a
subcommand runs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence


class UsageError(Exception):
    """A problem with the command line or its inputs: exit code 2."""


def _hw(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.replace("x", ",").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected H,W (two integers), got {text!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"H and W must be positive, got {text!r}")
    return h, w


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _load_model(ckpt: str):
    from unidepth_jax.formats import HubDownloadError, MissingDependencyError
    from unidepth_jax.inference import UniDepthV1

    try:
        return UniDepthV1.from_pretrained(ckpt)
    except (OSError, ValueError, HubDownloadError, MissingDependencyError) as e:
        raise UsageError(f"--ckpt {ckpt}: {e}") from e


# ---------------------------------------------------------------------------------------
# predict
# ---------------------------------------------------------------------------------------


def add_predict_args(p: argparse.ArgumentParser) -> None:
    """Arguments of `predict`."""
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="image files, folders or globs")
    p.add_argument("--ckpt", required=True, help="checkpoint folder (any supported layout)")
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument(
        "--intrinsics",
        help="fx,fy,cx,cy in pixels of the original image, or a 3x3 .npy/.txt/.json, or a "
        ".json mapping image names to K (images not in it use the predicted camera)",
    )
    p.add_argument(
        "--batch",
        type=_positive,
        default=None,
        help="images per device call (default: 1 on CPU, where batching is slower per image; "
        "4 on GPU/TPU)",
    )
    p.add_argument(
        "--exact",
        action="store_true",
        help="run `infer` at each image's own size (one compile per distinct size)",
    )
    p.add_argument("--recursive", action="store_true", help="descend into sub-folders")
    p.add_argument("--no-ply", action="store_true", help="skip the PLY point clouds")
    p.add_argument(
        "--ply-stride", type=_positive, default=1, help="keep every N-th pixel per axis in PLYs"
    )
    p.add_argument("--workers", type=_positive, default=2, help="reader and writer threads each")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    # Sequences and the viewer (unidepth_jax/sequence.py, unidepth_jax/viewer.py).
    p.add_argument(
        "--shared-camera",
        action="store_true",
        help="the inputs (one video, or image files/folders) are one sequence: predict the "
        "camera on --camera-frames frames, prompt every frame with their median K",
    )
    p.add_argument(
        "--camera-frames",
        type=_positive,
        default=None,
        help="frames, spread over the sequence, to predict the camera on (default: all)",
    )
    p.add_argument(
        "--viewer", action="store_true", help="also write <stem>.html: RGB, depth, 3D points"
    )
    p.add_argument(
        "--viewer-points",
        type=_positive,
        default=200_000,
        help="most points the viewer shows (every s-th pixel per axis; default 200000)",
    )


def run_predict(a: argparse.Namespace) -> int:
    """`predict`: write per-image outputs, print a summary; 1 if any image failed."""
    from unidepth_jax import predict

    try:
        # Bad intrinsics and empty input lists fail before the checkpoint loads.
        lookup = predict.parse_intrinsics(a.intrinsics)
    except (ValueError, OSError) as e:
        raise UsageError(str(e)) from e
    files, missing = predict.expand_inputs(a.inputs, a.recursive)
    if not files:
        raise UsageError(f"no input files found in {' '.join(missing) or a.inputs}")
    try:
        predict.prepare_out_dir(a.out)
    except ValueError as e:
        raise UsageError(str(e)) from e
    from unidepth_jax import sequence

    seq = None
    if sequence.wants_sequence(a) or a.camera_frames is not None:
        try:
            seq = sequence.open_from_args(a)
        except ValueError as e:
            raise UsageError(str(e)) from e
    model = _load_model(a.ckpt)
    if a.batch is None:
        import jax

        a.batch = 1 if jax.default_backend() == "cpu" else 4
    if seq is not None:
        try:
            summary = sequence.run_from_args(a, seq, model, lookup)
        except sequence.SequenceError as e:
            raise UsageError(str(e)) from e
        print(summary.text())
        return summary.exit_code
    summary = predict.predict_files(
        a.inputs,
        model,
        a.out,
        intrinsics=lookup,
        batch_size=a.batch,
        exact=a.exact,
        recursive=a.recursive,
        ply=not a.no_ply,
        ply_stride=a.ply_stride,
        workers=a.workers,
        progress=not a.no_progress,
        checkpoint=str(a.ckpt),
        viewer_points=a.viewer_points if a.viewer else None,
    )
    print(summary.text())
    return summary.exit_code


# ---------------------------------------------------------------------------------------
# export
# ---------------------------------------------------------------------------------------


def add_export_args(p: argparse.ArgumentParser) -> None:
    """Arguments of `export`."""
    p.add_argument("out", metavar="OUT", help="artifact folder to write")
    p.add_argument("--ckpt", required=True, help="checkpoint folder (any supported layout)")
    p.add_argument("--shape", type=_hw, required=True, help="input image H,W (uint8 RGB)")
    p.add_argument("--batch", type=_positive, default=1, help="batch size B")
    p.add_argument(
        "--with-intrinsics", action="store_true", help="take K (B, 3, 3) as a third input"
    )
    p.add_argument(
        "--platforms", default=None, help="comma-separated, e.g. cpu,cuda (default: this backend)"
    )


def run_export(a: argparse.Namespace) -> int:
    """`export`: serialise the jitted inference function and its params to OUT."""
    from unidepth_jax import export

    try:
        platforms = export.check_platforms(a.platforms.split(",")) if a.platforms else None
    except ValueError as e:
        raise UsageError(f"--platforms {a.platforms}: {e}") from e
    model = _load_model(a.ckpt)
    path = export.export_model(
        model,
        a.out,
        shape=a.shape,
        batch=a.batch,
        with_intrinsics=a.with_intrinsics,
        platforms=platforms,
        checkpoint=str(a.ckpt),
    )
    print(
        f"exported to {path} (needs only: pip install -r {path / 'requirements.txt'}; "
        f"run it with: python {path / 'run_exported.py'} --help)"
    )
    return 0


# ---------------------------------------------------------------------------------------
# convert
# ---------------------------------------------------------------------------------------


def add_convert_args(p: argparse.ArgumentParser) -> None:
    """Arguments of `convert` (also those of `python -m unidepth_jax.convert`)."""
    p.add_argument(
        "src",
        help="SRC to convert (folder, weights file, hf://owner/name); "
        "with --to-torch: the converted checkpoint CKPT",
    )
    p.add_argument("out", nargs="?", help="OUT converted checkpoint folder (not with --to-torch)")
    p.add_argument(
        "--to-torch",
        metavar="DST",
        help="export CKPT as DST.safetensors (or a "
        "folder DST with config.json + model.safetensors)",
    )
    p.add_argument(
        "--config",
        help="configs/*.py, an official config.json or a unidepth.json "
        "(default: the config.json beside the weights)",
    )
    p.add_argument(
        "--dtype",
        default=None,
        choices=["float32", "bfloat16", "float16", "keep"],
        help="params dtype (default: float32 when converting, keep when exporting)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    p.add_argument("--seed", type=int, default=0, help="decoder init seed (DINOv2 backbones)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_convert(a: argparse.Namespace) -> int:
    """`convert`: official/DINOv2 weights -> a converted folder, or back with --to-torch."""
    from unidepth_jax import convert

    progress = not a.no_progress
    try:
        if a.to_torch:
            if a.out is not None:
                raise UsageError("with --to-torch give exactly one positional argument, CKPT")
            s = convert.export_torch(a.src, a.to_torch, dtype=a.dtype, progress=progress)
            print(
                f"exported {s['tensors']} tensors (incl. {len(s['extras'])} unused official) "
                f"to {s['out']} in {s['seconds']:.1f} s"
            )
            return 0
        if a.out is None:
            raise UsageError("missing OUT: unidepth-jax convert SRC OUT")
        s = convert.convert_checkpoint(
            a.src,
            a.out,
            config=a.config,
            dtype=a.dtype or "float32",
            overwrite=a.overwrite,
            seed=a.seed,
            progress=progress,
        )
    # The converter's errors name the file and the problem; they are usage errors here
    # (HubDownloadError is a RuntimeError, MissingDependencyError an ImportError).
    except (OSError, ValueError, ImportError, RuntimeError) as e:
        raise UsageError(str(e)) from e
    print(
        f"converted {s['tensors']} tensors ({s['params']:,} params), kept "
        f"{len(s['extras'])} unused official tensors, dtype {s['dtype']}, in "
        f"{s['seconds']:.1f} s -> {s['out']}"
    )
    return 0


# Subcommand -> (help, add arguments, run). Others add their entries here.
COMMANDS: dict[
    str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]
] = {
    "predict": ("depth, points and camera for image files", add_predict_args, run_predict),
    "export": ("serialise inference with jax.export (StableHLO)", add_export_args, run_export),
    "convert": (
        "official UniDepth V1 / DINOv2 checkpoints -> converted folders, or back (--to-torch)",
        add_convert_args,
        run_convert,
    ),
}


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one sub-parser per COMMANDS entry."""
    parser = argparse.ArgumentParser(prog="unidepth-jax", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (help_, add, _) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        add(sp)
        sp.add_argument(
            "--compile-cache",
            metavar="DIR|off",
            default=None,
            help="persistent XLA compilation cache (default: $UNIDEPTH_JAX_CACHE or "
            "~/.cache/unidepth_jax/xla); 'off' disables it",
        )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    parser = build_parser()
    try:
        a = parser.parse_args(argv)
    except SystemExit as e:  # argparse: 2 on bad usage, 0 for --help
        return int(e.code or 0)
    from unidepth_jax import compilation

    compilation.enable_cache(a.compile_cache)
    try:
        return COMMANDS[a.command][2](a)
    except UsageError as e:
        print(f"unidepth-jax {a.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
