"""`medpnet register SOURCE TARGET` and `medpnet register --pairs pairs.json`: the whole MEDPNet pipeline.

Bad input (missing, corrupt, empty or NaN file, clouds that do not overlap) prints one line naming the file
on stderr and exits non-zero; `--debug` shows the traceback instead.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

EXIT_FAILED = 1  # a pair did not register (bad input, no overlap)
EXIT_USAGE = 2  # the command line, the config or the pairs file is wrong


class _Fail(Exception):
    """A failure already phrased for the user."""

    def __init__(self, message: str, code: int = EXIT_FAILED):
        super().__init__(message)
        self.code = code


def _load_target(path: Path):
    from storage import clouds

    return clouds.read_mesh(path) if clouds.is_mesh_file(path) else clouds.read_points(path)


def _read_inputs(source_path: Path, target_path: Path):
    """Both files as arrays (a mesh target as a Mesh); a problem comes back as _Fail naming the file."""
    from storage import clouds

    try:
        return clouds.read_points(source_path), _load_target(target_path)
    except clouds.InputError as e:
        raise _Fail(str(e)) from None


def _prior(prior: Path | None, source_pose: Path | None, target_pose: Path | None):
    """The robot-pose prior T_target_source, or None: from a prior file, or from the two views' inbox pose files
    (inv(T_world_sensor_target) T_world_sensor_source, as the nightly flow builds it). A bad file: _Fail naming it."""
    from storage.clouds import InputError
    from storage.mcap_ingest import read_pose_prior, read_prior_file

    if prior is not None and (source_pose is not None or target_pose is not None):
        raise _Fail("give either --prior or --source-pose/--target-pose, not both", EXIT_USAGE)
    if (source_pose is None) != (target_pose is None):
        raise _Fail("--source-pose and --target-pose go together (one pose file a view)", EXIT_USAGE)
    try:
        if prior is not None:
            return read_prior_file(prior)
        if source_pose is not None:
            return read_pose_prior(source_pose, target_pose)
    except InputError as e:
        raise _Fail(str(e)) from None
    return None


def _register_files(source_path: Path, target_path: Path, config, models, inputs=None, prior=None):
    """Read both files (unless `inputs` has them) and register them (`prior`: the robot-pose T_target_source);
    problems come back as _Fail."""
    from registration.pipeline import register

    source, target = inputs if inputs is not None else _read_inputs(source_path, target_path)
    try:
        result = register(source, target, config, models, prior_T_target_source=prior)
    except ValueError as e:
        # The pipeline names "source" or "target": say which file that is.
        msg = str(e)
        which = target_path if msg.startswith("target") else source_path
        raise _Fail(f"{which}: {msg}") from None
    return result, source, target


def _write_json(path: Path, data) -> None:
    from storage.clouds import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


def _summary(name: str, result) -> str:
    from registration import se3

    T = result.T_target_source
    shift = float((T[:3, 3] ** 2).sum() ** 0.5)
    stages = "  ".join(
        f"{k} {s.fitness:.2f}/{s.rmse_mm:.3f}mm/{s.seconds:.2f}s" for k, s in result.stages.items() if k != "fused"
    )
    w = result.fusion_weights
    lines = [
        f"{name}: fitness {result.fitness:.3f}, rmse {result.rmse_mm:.4f} mm, {result.seconds:.2f} s; "
        f"rotation {se3.rotation_angle_deg(T[:3, :3]):.3f} deg, translation {shift:.3f} mm; "
        f"weights icp {w.get('icp', float('nan')):.2f} / ndt {w.get('ndt', float('nan')):.2f}",
        # Each stage's rmse is its own measure (ICP: point-to-point on its final subsets, about a point spacing).
        f"  stages (fitness/own rmse/time): {stages}",
    ]
    coarse = result.stages.get("coarse")
    if coarse is not None and coarse.message:
        lines.append(f"  coarse: {coarse.message}")  # which hypothesis won, and whether a robot-pose prior was kept
    fused = result.stages.get("fused")
    extra = fused.extra if fused is not None else {}
    if extra.get("channel_scores_mm"):
        # One measure for all: the fusion's truncated point-to-plane residual on the target surface.
        scores = ", ".join(f"{k} {v:.4f}" for k, v in extra["channel_scores_mm"].items())
        pol = extra.get("polish", {})
        polish = "kept" if pol.get("kept") else ("not kept" if pol.get("ran") else "not run")
        if "symmetric" in pol:
            sym = pol["symmetric"]
            polish += f" (symmetric, directions {1000 * sym['split_mm']:.1f} um apart"
            polish += ")" if sym["kept_midpoint"] else ", too far: the forward one)"
        ref = extra.get("referee", {})
        referee = f"picked {ref['picked']}" if ref.get("ran") else "not run"
        lines.append(
            f"  on the target surface: {scores}, fused {fused.rmse_mm:.4f} mm; referee {referee}; polish {polish}"
        )
    if result.review:
        lines.append(f"  warning: {result.review}")
    return "\n".join(lines)


def _settings(config_path: Path | None, accuracy: bool = False):
    """The settings from the file (and the environment); `accuracy`: the fusion's accuracy setting on top."""
    from medpnet.settings import load_settings

    try:
        settings = load_settings(config_path)
    except Exception as e:  # YAML syntax, validation, missing file: one line naming the file
        raise _Fail(f"{config_path}: bad config ({' '.join(str(e).split())[:400]})", EXIT_USAGE) from None
    if accuracy:
        settings = settings.model_copy(update={"pipeline": settings.pipeline.accuracy()})
    return settings


def _models(pipeline_config):
    from registration.pipeline import load_models

    try:
        return load_models(pipeline_config)
    except (FileNotFoundError, ValueError) as e:
        raise _Fail(str(e), EXIT_USAGE) from None


def _read_pairs(path: Path) -> list[dict]:
    try:
        pairs = json.loads(path.read_text())
    except FileNotFoundError:
        raise _Fail(f"{path}: no such pairs file", EXIT_USAGE) from None
    except (OSError, ValueError) as e:
        raise _Fail(f"{path}: not a readable JSON pairs file ({e})", EXIT_USAGE) from None
    if not isinstance(pairs, list) or not all(
        isinstance(p, dict) and {"id", "source", "target"} <= set(p) for p in pairs
    ):
        raise _Fail(f'{path}: expected a JSON list of {{"id", "source", "target"}} objects', EXIT_USAGE)
    ids = [str(p["id"]) for p in pairs]
    if len(set(ids)) != len(ids):
        raise _Fail(f"{path}: pair ids must be unique", EXIT_USAGE)
    return pairs


def _run_pairs(pairs_path: Path, out: Path, settings, quiet: bool, debug: bool) -> int:
    from medpnet.progress import track

    pairs = _read_pairs(pairs_path)
    models = _models(settings.pipeline)
    base = pairs_path.resolve().parent
    rows, failed = [], 0

    def path(pair, key):
        return (
            None if pair.get(key) is None else (Path(pair[key]) if Path(pair[key]).is_absolute() else base / pair[key])
        )

    def prior_of(pair):
        if isinstance(pair.get("prior"), list):  # the 4x4 matrix itself, inline
            from storage.clouds import InputError
            from storage.mcap_ingest import prior_matrix

            try:
                return prior_matrix(pair["prior"], f"{pairs_path} (pair {pair['id']}, 'prior')")
            except InputError as e:
                raise _Fail(str(e)) from None
        return _prior(path(pair, "prior"), path(pair, "source_pose"), path(pair, "target_pose"))

    for pair in track(pairs, "registering", quiet=quiet):
        pid = str(pair["id"])
        src, tgt = path(pair, "source"), path(pair, "target")
        try:
            prior = prior_of(pair)
            result, _, _ = _register_files(src, tgt, settings.pipeline, models, prior=prior)
        except _Fail as e:
            rows.append({"id": pid, "error": str(e)})
            failed += 1
            continue
        except Exception as e:  # one pair's bug must not lose the others' results
            if debug:
                raise
            rows.append({"id": pid, "error": f"{type(e).__name__}: {e}"})
            failed += 1
            continue
        row = {"id": pid, **result.to_json()}
        if result.error:
            row["error"] = f"{src} -> {tgt}: {result.error}"
            failed += 1
        rows.append(row)
    _write_json(out, rows)
    for row in rows:
        if row.get("error"):
            typer.echo(f"error: pair {row['id']}: {row['error']}", err=True)
    typer.echo(f"registered {len(rows) - failed} of {len(rows)} pairs; wrote {out}")
    return EXIT_FAILED if failed else 0


def register_command(
    source: Path | None = typer.Argument(None, help="Source scan (PLY/PCD/XYZ/NPY...)."),
    target: Path | None = typer.Argument(None, help="Target scan, or a CAD mesh (STL/OBJ/PLY with faces)."),
    out: Path | None = typer.Option(None, "--out", help="Write the result JSON here (a list with --pairs)."),
    config: Path | None = typer.Option(None, "--config", "-c", help="YAML from `medpnet config dump`."),
    archive: Path | None = typer.Option(None, "--archive", help="Also write an MCAP archive of the result."),
    pairs: Path | None = typer.Option(
        None,
        "--pairs",
        help='JSON list of {"id", "source", "target"} (optional "prior": a file or a 4x4 list, or "source_pose" and '
        '"target_pose").',
    ),
    prior: Path | None = typer.Option(
        None,
        "--prior",
        help="Robot-pose prior: JSON with a 4x4 T_target_source (mm), or a result JSON of an earlier run.",
    ),
    source_pose: Path | None = typer.Option(
        None, "--source-pose", help="The source view's pose file (view-<k>.pose.json: T_world_tcp, T_tcp_sensor)."
    ),
    target_pose: Path | None = typer.Option(
        None, "--target-pose", help="The target view's pose file, with --source-pose."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks."),
    accuracy: bool = typer.Option(
        False, "--accuracy", help="Symmetric full-resolution polish on every dense pair: ~half the error, ~2 s more."
    ),
):
    """Register SOURCE to TARGET (coarse -> ICP || NDT -> fusion) and print the transform that maps source to target."""
    try:
        code = _main(
            source, target, out, config, archive, pairs, quiet, debug, accuracy, (prior, source_pose, target_pose)
        )
    except _Fail as e:
        if debug:
            raise
        typer.echo(f"error: {e}", err=True)
        code = e.code
    except KeyboardInterrupt:
        raise
    except Exception as e:
        if debug:
            raise
        typer.echo(f"error: {type(e).__name__}: {e} (rerun with --debug for the traceback)", err=True)
        code = EXIT_FAILED
    if code:
        raise typer.Exit(code)


def _main(source, target, out, config, archive, pairs, quiet, debug, accuracy=False, priors=(None, None, None)) -> int:
    if pairs is not None:
        if source is not None or target is not None:
            raise _Fail("give either SOURCE TARGET or --pairs, not both", EXIT_USAGE)
        if any(p is not None for p in priors):
            raise _Fail(
                'with --pairs a pair\'s prior goes in the pairs file ("prior" or "source_pose"/"target_pose")',
                EXIT_USAGE,
            )
        if out is None:
            raise _Fail("--pairs needs --out FILE.json", EXIT_USAGE)
        if archive is not None:
            raise _Fail("--archive is for one pair; the nightly flow archives batches", EXIT_USAGE)
        return _run_pairs(pairs, out, _settings(config, accuracy), quiet, debug)
    if source is None or target is None:
        raise _Fail("give SOURCE and TARGET (or --pairs FILE.json)", EXIT_USAGE)
    settings = _settings(config, accuracy)
    inputs = _read_inputs(source, target)  # before loading models: a bad file fails in milliseconds
    prior_T = _prior(*priors)
    models = _models(settings.pipeline)
    result, src_pts, tgt_pts = _register_files(source, target, settings.pipeline, models, inputs, prior=prior_T)
    data = result.to_json()
    if out is not None:
        _write_json(out, data)
    if archive is not None:
        from storage.mcap_archive import write_result_archive

        tgt_arr = tgt_pts if not hasattr(tgt_pts, "vertices") else tgt_pts.vertices
        write_result_archive(
            archive,
            result,
            src_pts,
            tgt_arr,
            config_json=settings.pipeline.model_dump(mode="json"),
            pair={"source": str(source), "target": str(target)},
        )
    typer.echo(_summary(f"{source} -> {target}", result))
    if out is not None:
        typer.echo(f"wrote {out}")
    if archive is not None:
        typer.echo(f"wrote {archive}")
    if result.error:
        typer.echo(f"error: {source} -> {target}: {result.error}", err=True)
        return EXIT_FAILED
    return 0


def register(app: typer.Typer) -> None:
    app.command("register")(register_command)
