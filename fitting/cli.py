"""The ``pbrfit`` command: a thin layer over the library.

    pbrfit render PRESET [--texture F] [--height F] [--normals F] [--skybox DIR] [--spp N] [--size WxH] --out FILE
    pbrfit render --model FILE.glb|FILE.gltf [--skybox DIR | --env FILE] --out FILE
    pbrfit presets
    pbrfit demo --out DIR
    pbrfit fit CONFIG.toml --out DIR [--resume | --overwrite]
    pbrfit study STUDY.toml --out DIR [--scheduler ADDRESS] [--workers N] [--resume]

User mistakes (a missing or unreadable file, an unknown preset, a bad size,
an option out of range, an output that cannot be written) print one line,
``pbrfit: error: ...``, and exit with status 2; nothing is left half-written.
``docs/reliability.md`` lists the limits and the messages.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

# Flags that feed a preset option, and the option names they may go to (first match wins).
_ASSET_FLAGS = {
    "texture": ("texture", "albedo"),
    "height": ("height",),
    "normals": ("normals",),
    "skybox": ("skybox",),
    "metalness": ("metalness",),
    "roughness": ("roughness",),
    "occlusion": ("occlusion",),
    "emissive": ("emissive",),
}


class UserError(Exception):
    """A mistake in the command line or its files; printed as one line."""


class _Parser(argparse.ArgumentParser):
    """argparse whose mistakes are one ``pbrfit: error:`` line, raised so that ``main()`` returns 2 in-process."""

    def error(self, message):
        raise UserError(message.removeprefix("argument "))


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pbrfit", description="Differentiable rendering of the course's materials, "
                     "and inverse material fitting (Mitsuba 3 + Dr.Jit).")
    commands = parser.add_subparsers(dest="command", required=True)

    render = commands.add_parser("render", help="render a preset or a glTF model to PNG (sRGB) or EXR (linear HDR)")
    render.add_argument("preset", nargs="?", help="preset name (see `pbrfit presets`)")
    render.add_argument("--model", type=Path, help="a .glb or .gltf file to render instead of a preset")
    for flag in _ASSET_FLAGS:
        render.add_argument(f"--{flag}", type=Path, help=f"{flag} image (or folder) for the preset")
    render.add_argument("--env", type=Path, help="environment image (equirectangular) or cube-map folder")
    render.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="any other preset option (numbers, x,y,z, true/false, none, or text)")
    render.add_argument("--spp", type=int, help="samples per pixel, 1 to 65536")
    render.add_argument("--size", help="image size WIDTHxHEIGHT, e.g. 512x512 (at most 4096x4096 pixels)")
    render.add_argument("--seed", type=int, default=0, help="sampler seed, 0 to 2**32 - 1")
    render.add_argument("--denoise", action="store_true",
                        help="denoise the picture (Intel Open Image Denoise, CPU): for looking at, not for measuring")
    render.add_argument("--out", type=Path, required=True, help="output .png (tonemapped sRGB) or .exr (linear)")

    commands.add_parser("presets", help="list the presets and their options")

    demo = commands.add_parser("demo", help="render the course gallery (and a short fit) into a folder with index.html")
    demo.add_argument("--out", type=Path, required=True)
    demo.add_argument("--quick", action="store_true", help="smaller images, fewer samples, no fit (a smoke test)")
    demo.add_argument("--no-fit", action="store_true", help="skip the short fit at the end")

    fit = commands.add_parser("fit", help="fit material maps to target images, from a TOML config")
    fit.add_argument("config", type=Path)
    fit.add_argument("--out", type=Path, required=True)
    again = fit.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    again.add_argument("--overwrite", action="store_true", help="start again in an --out that holds another fit")

    study = commands.add_parser("study", help="many fits (grid x methods x seeds) on a Dask cluster, with charts")
    study.add_argument("study", type=Path, help="the study file (TOML, see docs/studies.md)")
    study.add_argument("--out", type=Path, required=True)
    study.add_argument("--scheduler", help="an existing Dask scheduler, e.g. tcp://HOST:8786 (default: a local "
                       "cluster sized to this machine)")
    study.add_argument("--workers", type=int, help="worker processes of the local cluster")
    study.add_argument("--resume", action="store_true", help="keep the finished runs, resume the interrupted ones")
    return parser


def _parse_value(text: str):
    """A ``--set`` value: true/false, none, an int, a float, numbers separated by commas, or else text.

    Nothing is judged here: each preset option's rule (``scenes.presets.options``) refuses what it cannot
    take, NaN and infinity included, naming the option.
    """
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered == "none":
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    if "," in text:
        parts = [_parse_value(p) for p in text.split(",")]
        if all(isinstance(p, (int, float)) for p in parts):
            return tuple(parts)
    return text


def _check_output(path: Path) -> None:
    """Refuse an output that could not be written, before the render spends its time."""
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        # Renders are references and fit targets: JPEG's lossy 8x8 blocks would become part of the picture.
        raise UserError(f"{path}: JPEG output is not written (lossy); the output must end in .png (sRGB) "
                        "or .exr (linear HDR)")
    if suffix not in (".png", ".exr"):
        raise UserError(f"{path}: the output must end in .png (sRGB) or .exr (linear HDR)")
    if path.is_dir():
        raise UserError(f"{path}: is a folder; name the image file to write, e.g. {path / ('render' + suffix)}")
    folder = _nearest_existing(path.parent)
    if not folder.is_dir():
        raise UserError(f"{path}: cannot be written: {folder} is a file, not a folder")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise UserError(f"{path}: cannot be written in {folder}: {exc.strerror or exc}") from None


def _nearest_existing(folder: Path) -> Path:
    """``folder``, or its closest ancestor that exists (the missing folders are made when writing)."""
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def _write_output(path: Path, image) -> None:
    """Write beside the target and rename, so that a failed write never leaves a half-written image.

    The output was checked before rendering; should writing still fail (a full disk, a folder removed
    meanwhile), the render is kept as an EXR in the temporary folder and the error line says where.
    """
    from scenes.images import write_image

    partial = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, partial = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
        os.close(handle)
        write_image(partial, image)
        os.replace(partial, path)
    except OSError as exc:
        raise UserError(f"{path}: cannot be written ({exc.strerror or exc}); {_keep(path, image)}") from None
    finally:
        if partial is not None and os.path.exists(partial):
            os.remove(partial)


def _keep(path: Path, image) -> str:
    """Save a render that could not go where asked, so that its time is not lost; say where it went."""
    from scenes.images import write_image

    try:
        handle, kept = tempfile.mkstemp(prefix=f"pbrfit-{path.stem}-", suffix=".exr")
        os.close(handle)
        write_image(kept, image)
    except OSError as exc:
        return f"the render could not be kept either ({exc.strerror or exc})"
    return f"the render is kept in {kept}"


def _render_command(args) -> int:
    from scenes import presets
    from scenes.presets.options import SEED, SPP

    from .render import render, render_denoised

    _check_output(args.out)
    # --spp 0 must not mean "the preset's default"; a seed must fit the sampler's 32 bits.
    spp = None if args.spp is None else SPP.check("--spp", args.spp)
    SEED.check("--seed", args.seed)
    if args.model is not None:
        if args.preset:
            raise UserError("give either a preset or --model, not both")
        scene = _model_scene(args)
    else:
        if not args.preset:
            raise UserError("name a preset (see `pbrfit presets`) or give --model FILE.glb")
        if args.preset not in presets.PRESETS:
            raise UserError(f"unknown preset {args.preset!r}; choose one of: {', '.join(sorted(presets.PRESETS))}")
        overrides = _preset_overrides(args, presets.PRESETS[args.preset].options, spp)
        scene = presets.preset(args.preset, **overrides)
    render_for_display = render_denoised if args.denoise else render
    image = render_for_display(scene, spp=spp, seed=args.seed, desc=args.preset or args.model.name)
    _write_output(args.out, image)
    print(f"wrote {args.out} ({image.shape[1]}x{image.shape[0]})")
    return 0


def _preset_overrides(args, options: dict, spp: int | None) -> dict:
    """The preset options the flags and ``--set`` give; an option given twice is a mistake, not a silent pick."""
    from scenes.presets.common import parse_size

    overrides, given_by = {}, {}

    def give(name, value, source):
        if name in overrides:
            raise UserError(f"{source}: {name} is already given by {given_by[name]}; give it once")
        overrides[name], given_by[name] = value, source

    for flag, names in _ASSET_FLAGS.items():
        value = getattr(args, flag)
        if value is None:
            continue
        if not value.exists():
            raise UserError(f"{value}: no such file or folder (given to --{flag})")
        target = next((n for n in names if n in options), None)
        if target is None:
            raise UserError(f"preset {args.preset!r} takes no --{flag}; its options are: {', '.join(options)}")
        give(target, str(value), f"--{flag}")
    if args.env is not None:
        if "skybox" not in options:
            raise UserError(f"preset {args.preset!r} takes no --env")
        give("skybox", str(args.env), "--env")
    if args.size is not None:
        give("size", parse_size(args.size, "--size"), "--size")
    if spp is not None:
        give("spp", spp, "--spp")
    for item in args.set:
        name, sep, text = item.partition("=")
        if not sep:
            raise UserError(f"--set takes NAME=VALUE, got {item!r}")
        give(name.strip(), _parse_value(text.strip()), f"--set {name.strip()}")
    return overrides


def _model_scene(args) -> dict:
    from scenes.environments import model_in_skybox
    from scenes.presets.common import parse_size

    if args.skybox is not None and args.env is not None:
        raise UserError("give --skybox or --env, not both")
    # A model brings its own textures: a preset's flags would be silently ignored, so they are refused.
    ignored = [f"--{flag}" for flag in _ASSET_FLAGS if flag != "skybox" and getattr(args, flag) is not None]
    if args.set:
        ignored.append("--set")
    if ignored:
        raise UserError(f"--model takes no {', '.join(ignored)} (only --skybox or --env, --size, --spp, --seed)")
    size = parse_size(args.size, "--size") if args.size is not None else (512, 512)
    return model_in_skybox(args.model, args.skybox or args.env, size=size, spp=64 if args.spp is None else args.spp)


def _presets_command(args) -> int:
    from scenes.presets import PRESETS

    for entry in PRESETS.values():
        print(f"{entry.name:16s} {entry.course:12s} {entry.summary}")
        for name, default in entry.options.items():
            print(f"{'':16s} {name}={default!r}: {entry.rules[name].describe()}")
    return 0


def _demo_command(args) -> int:
    from .demo import run_demo

    try:
        index = run_demo(args.out, quick=args.quick, fit=not (args.no_fit or args.quick))
    except RuntimeError as exc:  # some pictures failed; the others are written and indexed
        print(f"pbrfit: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {index}")
    return 0


def _fit_command(args) -> int:
    return run_fit_command(args.config, args.out, resume=args.resume, overwrite=args.overwrite)


def run_fit_command(config_path, out_dir, resume: bool = False, overwrite: bool = False) -> int:
    """``pbrfit fit``: 0 done, 1 diverged or failed late (best maps kept), 2 a user error or a fit that could not
    start (its kernels failed to compile), 130 interrupted."""
    from scenes.errors import AssetError

    from . import ConfigError, FitError, fit, load_config

    try:
        config = load_config(config_path)
        result = fit(config, out_dir, resume=resume, overwrite=overwrite)
    except (ConfigError, AssetError, FitError) as error:
        return _fail(error)
    except KeyboardInterrupt:  # while the targets render or the kernels compile
        checkpoint = Path(out_dir) / "checkpoint" / "state.npz"
        if checkpoint.is_file():
            print(f"pbrfit: interrupted; {checkpoint} is kept as it was; continue with --resume", file=sys.stderr)
        else:
            print("pbrfit: interrupted before the first step; nothing saved", file=sys.stderr)
        return 130
    if result.status == "interrupted":
        print(f"pbrfit: {result.message}", file=sys.stderr)
        return 130
    if result.status in ("diverged", "failed"):
        print(f"pbrfit: error: {result.message}", file=sys.stderr)
        return 1
    for line in result.report.get("warnings") or []:
        print(f"pbrfit: warning: {line}", file=sys.stderr)
    errs = ", ".join(f"{n} RMSE {p['rmse_seen']:.3f} ({100 * p['seen_fraction']:.0f}% seen)"
                     for n, p in result.report["params"].items() if p.get("rmse_seen") is not None)
    analysis = result.report.get("analysis_seconds") or 0.0
    print(f"pbrfit: done in {result.report['seconds']:.1f} s, {result.report['iterations']} steps"
          + (f" (and {analysis:.1f} s of analysis)" if analysis else "")
          + (f"; {errs}" if errs else "") + f"; outputs in {out_dir} (open {Path(out_dir) / 'index.html'})")
    return 0


def _study_command(args) -> int:
    from .study import run_study_command

    return run_study_command(args.study, args.out, scheduler=args.scheduler, workers=args.workers,
                             resume=args.resume)


def main(argv=None) -> int:
    try:
        args = _parser().parse_args(argv)
    except UserError as exc:
        return _fail(exc)
    handlers = {"render": _render_command, "presets": _presets_command, "demo": _demo_command, "fit": _fit_command,
                "study": _study_command}
    try:
        # Imported here so that `pbrfit --help` is instant and bootstrap errors are reported as one line.
        import materials  # noqa: F401
        from scenes.errors import AssetError

        try:
            return handlers[args.command](args)
        except (AssetError, UserError, FileNotFoundError) as exc:
            return _fail(exc)
        except ValueError as exc:  # presets' and plugins' checks of user-given values
            return _fail(exc)
    except KeyboardInterrupt:
        print("pbrfit: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        # materials.BackendError (no usable libLLVM, bad PBRFIT_VARIANT); matched by name because
        # the package that defines it is the one whose import just failed.
        if type(exc).__name__ == "BackendError":
            return _fail(exc)
        raise


def _fail(exc: BaseException) -> int:
    message = " ".join(str(exc).split())
    print(f"pbrfit: error: {message}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
