"""The ``codesign`` command line: a thin layer over :mod:`codesign.pipeline`.

Exit codes: 0 success; 2 bad input: an :class:`~codesign.errors.InputError` (a scene file, card, mesh, dataset
or option the user must fix) or a usage error, one line on stderr, no traceback unless ``--debug``; 1 any
other exception (a bug: one line naming it and ``--debug``); 130 interrupted (Ctrl-C; ``--resume`` continues).

Every scene key can be set with ``--set TABLE.KEY=VALUE`` (:func:`codesign.config.parse_set`) on the commands
that read a scene; the named options (``--seed``, ``--steps``, ...) are applied after the ``--set`` items, so
they win for the key they name; both win over the scene file (and a preset fills only the keys none of them set).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from codesign.config import PRESETS, TABLES, describe_keys, merge_overrides, parse_set
from codesign.errors import InputError

__all__ = ["main", "app"]

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Find the smallest change to an object's appearance that makes a frozen perception model succeed.",
)

_STATE = {"debug": False}

Out = Annotated[Path, typer.Option("--out", "-o", help="Run folder to write (never overwritten without --force).")]
Force = Annotated[bool, typer.Option("--force", help="Replace an existing run folder (swapped in only on success).")]
Resume = Annotated[bool, typer.Option("--resume", help="Continue an interrupted run in --out.")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")]
Seed = Annotated[Optional[int], typer.Option("--seed", help="Override \\[scene] seed.")]
Mesh = Annotated[Optional[str], typer.Option("--mesh", help="Override \\[object] mesh (a path, or procedural:can).")]
Est = Annotated[Optional[str], typer.Option("--estimator", help="Override \\[estimator] card (a card.toml path or zoo:NAME).")]
Sets = Annotated[Optional[list[str]], typer.Option(
    "--set", metavar="TABLE.KEY=VALUE",
    help="Set any scene key (repeatable), e.g. --set optimize.lam=0.03; VALUE is TOML (0.3, true, [640, 480], "
         "'\"text:3\"'), else a bare string. The named options win over --set for their key. Keys: below.")]


def _keys_epilog(tables: tuple[str, ...]) -> str:
    """The --help epilog of a command that reads a scene: every key it reads, with type, default and summary."""
    try:
        from rich.markup import escape
    except ImportError:  # pragma: no cover - typer without rich prints the text as it is
        escape = str  # noqa: E731
    head = ("Scene keys (--set TABLE.KEY=VALUE; `codesign keys --full` prints their whole documentation; "
            "every key is documented in codesign/config.py):")
    return "\n".join([head, *(escape(line) for line in describe_keys(tables, summary_chars=60))])


_SCENE_TABLES = tuple(TABLES)
_TRAIN_TABLES = ("scene", "object", "views", "train")
_SYNTH_TABLES = ("scene", "object", "views", "frames")


@app.callback()
def _root(debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks.")] = False) -> None:
    _STATE["debug"] = debug


def _overrides(seed=None, mesh=None, estimator=None, sets=None, **sections):
    """``--set`` items, then the named options over them (a named option wins for its key)."""
    ov: dict[str, dict] = {}
    if seed is not None:
        ov.setdefault("scene", {})["seed"] = seed
    for sec, kv in sections.items():
        kv = {k: v for k, v in kv.items() if v is not None}
        if kv:
            ov.setdefault(sec, {}).update(kv)
    cli_paths = {}
    if mesh is not None:
        cli_paths["mesh"] = mesh
    if estimator is not None:
        cli_paths["estimator"] = estimator
    from codesign.pipeline import SceneOverrides

    return SceneOverrides(merge_overrides(parse_set(sets), ov), cli_paths)


@app.command(epilog=_keys_epilog(_SCENE_TABLES))
def optimize(
    scene: Annotated[Path, typer.Argument(help="Scene file (TOML), e.g. scenes/default.toml.")],
    out: Out = Path("runs/optimize"),
    mesh: Mesh = None,
    estimator: Est = None,
    seed: Seed = None,
    preset: Annotated[Optional[str], typer.Option("--preset", help=f"Override \\[optimize] preset: {' | '.join(PRESETS)} (seed001: NeRF-Frenemy's setting).")] = None,
    steps: Annotated[Optional[int], typer.Option("--steps", help="Override \\[optimize] steps.")] = None,
    train_seconds: Annotated[Optional[float], typer.Option("--train-seconds", help="Override \\[train] max_seconds.")] = None,
    base: Annotated[Optional[Path], typer.Option("--base", help="Reuse a base-field checkpoint (from codesign train).")] = None,
    sweep: Annotated[bool, typer.Option("--sweep", help="Also run the λ sweep of \\[optimize] lambdas (Pareto front).")] = False,
    crosscheck: Annotated[Optional[bool], typer.Option("--crosscheck/--no-crosscheck", help="Mitsuba cross-check.")] = None,
    refine_object_pose: Annotated[Optional[bool], typer.Option(
        "--refine-object-pose/--no-refine-object-pose",
        help="Override \\[optimize] refine_object_pose: align each frame's object pose to its photo before co-design.")] = None,
    set_: Sets = None,
    resume: Resume = False,
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """Train the base NeRF, optimise the perturbation, evaluate, bake, cross-check and write the report."""
    from codesign import pipeline

    ov = _overrides(seed, mesh, estimator, set_, optimize={"preset": preset, "steps": steps, "refine_object_pose": refine_object_pose},
                    train={"max_seconds": train_seconds}, crosscheck={"enabled": crosscheck})
    report = pipeline.run_optimize(scene, out=out, base_checkpoint=base, sweep=sweep, resume=resume, force=force,
                                   quiet=quiet, overrides=ov)
    typer.echo(f"report: {report}")


@app.command(epilog=_keys_epilog(_TRAIN_TABLES))
def train(
    source: Annotated[Path, typer.Argument(help="Scene file (TOML), a transforms.json, or an LLFF folder.")],
    out: Out = Path("runs/train"),
    max_seconds: Annotated[Optional[float], typer.Option("--max-seconds", help="Training time budget.")] = None,
    steps: Annotated[Optional[int], typer.Option("--steps", help="Training step budget.")] = None,
    field: Annotated[Optional[str], typer.Option("--field", help="fast | vanilla")] = None,
    views: Annotated[Optional[int], typer.Option("--views", help="Override \\[views] count (scene files).")] = None,
    downscale: Annotated[Optional[int], typer.Option(
        "--downscale", min=1, max=64,
        help="Datasets: train and evaluate on images and intrinsics reduced by this integer factor (area filter; "
             "default 1, LLFF folders 8). Override \\[train] downscale.")] = None,
    video: Annotated[Optional[bool], typer.Option(
        "--video/--no-video", help="Render a path video through the training cameras, images/path.gif "
                                   "(default: on for datasets, off for scene files).")] = None,
    object_only: Annotated[Optional[bool], typer.Option(
        "--object-only/--whole-scene",
        help="Model the object alone (needs masks) or the whole unbounded scene (contracted; masks ignored). "
             "Default: decided by the data (masks: object only; none: whole scene; LLFF: NDC). "
             "Override \\[train] scene_model.")] = None,
    refine_poses: Annotated[Optional[bool], typer.Option(
        "--refine-poses/--no-refine-poses",
        help="Datasets (transforms.json): refine the training cameras' poses jointly with a field first (staged, "
             "coarse-to-fine), train at the refined poses, optimise the held-out poses against the result, and "
             "write the poses (checkpoints/transforms.json) and each camera's confidence "
             "(checkpoints/pose_confidence.json). Override \\[train] refine_poses.")] = None,
    mesh: Mesh = None,
    seed: Seed = None,
    set_: Sets = None,
    resume: Resume = False,
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """Train a base field and write metrics.json (held-out PSNR/SSIM) and a checkpoint.

    A dataset (transforms.json, LLFF folder) is trained in the scene box its files carry (aabb, scene_box,
    instant-ngp's aabb_scale, nerfstudio's transform/scale, LLFF bounds) or one estimated from its cameras and
    SfM points (said in one line), with every 8th view held out (--set views.heldout_every=K to change).
    With masks the field models the object alone; without, the whole scene (space beyond a box holding the
    scene box and the cameras contracted, mip-NeRF 360 style); --object-only / --whole-scene override that.
    """
    from codesign import pipeline

    scene_model = None if object_only is None else ("object" if object_only else "whole")
    ov = _overrides(seed, mesh, None, set_, train={"max_seconds": max_seconds, "steps": steps, "field": field,
                                                   "downscale": downscale, "scene_model": scene_model,
                                                   "refine_poses": refine_poses},
                    views={"count": views})
    path = pipeline.run_train(source, out=out, resume=resume, force=force, quiet=quiet, video=video, overrides=ov)
    typer.echo(f"metrics: {path}")


@app.command()
def evaluate(
    run: Annotated[Path, typer.Argument(help="A run folder written by codesign train or optimize.")],
    video: Annotated[bool, typer.Option("--video", help="Also render an orbit GIF.")] = False,
    quiet: Quiet = False,
) -> None:
    """Re-evaluate a run's base field on its held-out views (PSNR, SSIM; orbit video)."""
    from codesign import pipeline

    path = pipeline.run_evaluate(run, video=video, quiet=quiet)
    typer.echo(f"metrics: {path}")


@app.command(name="crosscheck")
def crosscheck_cmd(
    run: Annotated[Path, typer.Argument(help="A completed codesign optimize run folder.")],
    spp: Annotated[Optional[int], typer.Option("--spp", help="Samples per pixel.")] = None,
    quiet: Quiet = False,
) -> None:
    """Mitsuba 3 renders of the original and baked mesh under several lights, through the same estimator."""
    from codesign import pipeline

    path = pipeline.run_crosscheck(run, spp=spp, quiet=quiet)
    typer.echo(f"metrics: {path}")


@app.command(epilog=_keys_epilog(_SYNTH_TABLES))
def synth(
    scene: Annotated[Path, typer.Argument(help="Scene file (TOML) whose [object], [views] and [frames] to render.")],
    out: Out = Path("runs/synth"),
    mesh: Mesh = None,
    seed: Seed = None,
    set_: Sets = None,
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """Mesh → posed views (transforms.json with masks and depth) and scene frames (frames.json)."""
    from codesign import pipeline

    path = pipeline.run_synth(scene, out=out, force=force, quiet=quiet, overrides=_overrides(seed, mesh, None, set_))
    typer.echo(f"dataset: {path}")


@app.command()
def bench(
    names: Annotated[Optional[list[str]], typer.Argument(help="Benchmarks to run (default: all).")] = None,
    out: Out = Path("benchmarks/results"),
    list_: Annotated[bool, typer.Option("--list", help="Name the benchmarks and exit.")] = False,
    quick: Annotated[bool, typer.Option("--quick", help="Smaller sizes (minutes, not tens of minutes).")] = False,
) -> None:
    """Speed-against-error benchmarks: JSON + Markdown (+ plots) per benchmark under --out."""
    from codesign import bench as bench_mod

    if list_:
        for name, doc in bench_mod.describe().items():
            typer.echo(f"{name:12s} {doc}")
        return
    for path in bench_mod.run(names or [], out=out, quick=quick):
        typer.echo(f"wrote {path}")


@app.command()
def photos2dataset(
    images: Annotated[Path, typer.Argument(help="Folder of photos of the object.")],
    out: Out = Path("runs/dataset"),
    matcher: Annotated[str, typer.Option("--matcher", help="exhaustive | sequential (video frames)")] = "exhaustive",
    camera: Annotated[str, typer.Option("--camera", help="PINHOLE | OPENCV (shared by all images)")] = "OPENCV",
    masks: Annotated[Optional[Path], typer.Option("--masks", help="Folder of object masks (same file names).")] = None,
    auto_masks: Annotated[bool, typer.Option(
        "--auto-masks",
        help="Estimate object masks (GrabCut from sparse points, made to agree across the photos, edges matted).")] = False,
    force: Force = False,
) -> None:
    """Structure from motion (pycolmap) → transforms.json and LLFF poses_bounds.npy."""
    from codesign.data import sfm

    path = sfm.photos_to_dataset(images, out, matcher=matcher, camera_model=camera, mask_dir=masks,
                                 auto_masks=auto_masks, force=force)
    typer.echo(f"dataset: {path}")


@app.command()
def keys(
    tables: Annotated[Optional[list[str]], typer.Argument(help=f"Tables to list (default: all): {', '.join(TABLES)}.")] = None,
    full: Annotated[bool, typer.Option("--full", help="Each key's whole documentation, not its first sentence.")] = False,
) -> None:
    """Every scene-file key, grouped by table: TABLE.KEY (type, default) and what it does (settable with --set)."""
    unknown = [t for t in tables or () if t not in TABLES]
    if unknown:
        raise InputError(f"unknown table {unknown[0]!r} (known: {', '.join(TABLES)})")
    for line in describe_keys(tables or None, full=full):
        typer.echo(line)


@app.command(name="sweep")
def sweep_cmd(
    sweep_file: Annotated[Path, typer.Argument(help="Sweep file (TOML): \\[sweep] scene and seeds, \\[grid] TABLE.KEY = \\[values], \\[\\[trial]] tables.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Sweep folder: trials/, bases/, summary.json/.csv, report.html.")] = Path("runs/sweep"),
    address: Annotated[Optional[str], typer.Option("--address", help="Join a running Ray cluster (HOST:PORT from `ray start --head`); default: Ray in this process.")] = None,
    max_concurrent: Annotated[Optional[int], typer.Option("--max-concurrent", min=1, help="At most N tasks (trials, base fields) at once.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Skip the finished trials in --out, run the rest.")] = False,
    quiet: Quiet = False,
) -> None:
    """Run every trial of a sweep file as a Ray task (one optimize run folder each, bases shared); summary and report."""
    from codesign.sweep import run_sweep

    try:
        report = run_sweep(sweep_file, out=out, address=address, max_concurrent=max_concurrent, resume=resume,
                           quiet=quiet)
    except KeyboardInterrupt:  # typer makes a bare one a return value (130) that main() does not pass on
        raise typer.Abort() from None
    typer.echo(f"report: {report}")


def _one_line(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()
    return msg[0] if msg else type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the exit code (0 ok, 2 bad input (InputError, usage), 1 internal error)."""
    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    # --debug is accepted anywhere on the line (README lists it among the common options), not only before
    # the subcommand, where typer's root callback reads it.
    argv = (["--debug"] if debug else []) + [a for a in argv if a != "--debug"]
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        rv = app(args=argv, prog_name="codesign", standalone_mode=False)
        if rv == 130:  # typer turns a KeyboardInterrupt inside a command into this return value
            print("codesign: interrupted (rerun with --resume to continue)", file=sys.stderr)
            return 130
        return 0
    except InputError as exc:  # validated user input only: any other ValueError is a bug (exit 1 below)
        if debug:
            raise
        print(f"codesign: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except (typer.Abort, KeyboardInterrupt):
        print("codesign: interrupted (rerun with --resume to continue)", file=sys.stderr)
        return 130
    except typer.Exit as exc:
        return int(getattr(exc, "exit_code", 0) or 0)
    except SystemExit as exc:
        return int(exc.code or 0)
    except Exception as exc:  # noqa: BLE001 - the one place that turns crashes into exit code 1
        if isinstance(exc, typer.TyperException) or hasattr(exc, "format_message"):
            # Usage errors (unknown option, missing argument) are bad input.
            fmt = getattr(exc, "format_message", None)
            msg = (fmt() if fmt else _one_line(exc)).strip()
            if msg:  # `codesign` alone prints the help and raises an empty usage error
                print(f"codesign: error: {msg}", file=sys.stderr)
            return 2
        if debug:
            raise
        print(f"codesign: internal error: {type(exc).__name__}: {_one_line(exc)} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1


def entry() -> None:  # pragma: no cover - the console script
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    entry()
