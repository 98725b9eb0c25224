"""``orgdata compose``: put an object into a photo, in the photo's perspective, with its shadow."""
from __future__ import annotations

from pathlib import Path

import click


def _numbers(option: str, text: str, n: int) -> list[float]:
    try:
        vals = [float(x) for x in str(text).split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(v == v and abs(v) != float("inf") for v in vals):
        names = {2: "U,V", 4: "U1,V1,U2,V2"}[n]
        raise click.UsageError(f"{option} {text!r}: give {names} ({n} numbers, comma-separated)")
    return vals


@click.command(name="compose")
@click.argument("source", type=click.Path(exists=True))
@click.option("--row", "row_ref", default=None,
              help="With a DATASET_DIR (or with --predictions): the view OBJECT_ID:VIEW.")
@click.option("--predictions", type=click.Path(exists=True, file_okay=False), default=None,
              help="Prediction shard set of `orgdata predict`: the object's pixel heights and fields "
                   "(camera recovered from the fields).")
@click.option("--fields", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With an IMAGE: EXR with ph_front, ph_back, latitude, up_x, up_y[, mask].")
@click.option("--background", required=True, type=click.Path(exists=True, dir_okay=False),
              help="The photo to put the object into.")
@click.option("--at", "at", required=True,
              help="U,V: background pixel (column, row) where the object's foot stands.")
@click.option("--out", required=True, type=click.Path(dir_okay=False),
              help="The composite (PNG, JPEG, ... by suffix), the background's size.")
@click.option("--camera", "camera_json", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Background camera JSON: vfov_deg, pitch_deg, roll_deg, or K and R.")
@click.option("--horizon", default=None,
              help="U1,V1,U2,V2: two points on the background's horizon line (with --vfov).")
@click.option("--vfov", type=float, default=None, help="With --horizon: vertical field of view, degrees.")
@click.option("--checkpoint", type=click.Path(exists=True), default=None,
              help="Background camera from the ORG network's fields predicted on the photo "
                   "(a run directory or .safetensors; needs the 'train' extra).")
@click.option("--device", default="cpu", show_default=True, help="With --checkpoint: torch device.")
@click.option("--camera-height", type=float, default=None,
              help="Background camera height above the ground in metres (default 1: scale-free).")
@click.option("--height-px", type=float, default=None,
              help="The object's image height at that spot, pixels (along the image's up direction).")
@click.option("--scale", type=float, default=None,
              help="Size factor: 1 = as large, relative to the camera's height, as in the object's "
                   "own photo (default when --height-px is not given).")
@click.option("--yaw", type=float, default=0.0, show_default=True,
              help="Turn the object about the vertical, degrees, clockwise seen from above "
                   "(0: the background camera sees the side the object's camera saw).")
@click.option("--light-azimuth", type=float, default=None,
              help="Sun azimuth, degrees in the background's ground frame: 0 = the camera's "
                   "heading (light behind the object), positive toward the right.")
@click.option("--light-elevation", type=float, default=None, help="Sun elevation above the ground, degrees.")
@click.option("--light-distance", type=float, default=None,
              help="Point light at this distance from the object's base (background frame units).")
@click.option("--softness", type=float, default=0.0, show_default=True,
              help="Angular diameter of the light, degrees (0 = hard shadow).")
@click.option("--samples", type=click.IntRange(min=1), default=32, show_default=True, help="Rays per pixel of a soft shadow.")
@click.option("--shadow-opacity", type=float, default=0.7, show_default=True,
              help="How dark full shadow makes the photo (0–1).")
@click.option("--supersample", type=click.IntRange(min=1), default=3, show_default=True,
              help="Sub-rays per pixel side of the object's re-render (soft edges).")
@click.option("--debug", "debug_dir", type=click.Path(file_okay=False), default=None,
              help="Also write the placed slab (PLY), the object mask, the shadow matte, ... here.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the soft-shadow samples.")
def compose(source, row_ref, predictions, fields, background, at, out, camera_json, horizon, vfov,
            checkpoint, device, camera_height, height_px, scale, yaw, light_azimuth,
            light_elevation, light_distance, softness, samples, shadow_opacity, supersample,
            debug_dir, seed):
    """Put the object of SOURCE into the --background photo, standing on its ground at --at,
    re-rendered in the photo's perspective, with its shadow.

    SOURCE is a DATASET_DIR (with --row; --predictions for predicted pixel heights) or an IMAGE
    (with --fields FIELDS.exr or --predictions DIR). The background camera comes from exactly
    one of --camera, --horizon with --vfov, or --checkpoint."""
    from ..compose import background_camera, compose as run_compose, read_object, read_photo, write_outputs
    from ..compose.compose import check_suffix
    from ..shadow import Light

    # --- checks that need no computation -------------------------------------------------------
    if (light_azimuth is None) != (light_elevation is None):
        raise click.UsageError("give --light-azimuth and --light-elevation together (or neither: "
                               "no shadow)")
    if height_px is not None and scale is not None:
        raise click.UsageError("give --height-px or --scale, not both")
    u, v = _numbers("--at", at, 2)
    hz = _numbers("--horizon", horizon, 4) if horizon is not None else None
    outp, bgp = Path(out), Path(background)
    protected = [bgp, Path(source)] + ([Path(fields)] if fields else [])
    if any(outp.resolve() == p.resolve() for p in protected):
        raise click.UsageError(f"--out {out} would overwrite an input: write the composite elsewhere")
    if debug_dir is not None and Path(debug_dir).exists() and not Path(debug_dir).is_dir():
        raise click.UsageError(f"--debug {debug_dir}: exists and is not a directory")
    from ..model.infer import resolve_device

    device = resolve_device(device)
    try:
        check_suffix(outp)
        light = None
        if light_azimuth is not None:
            light = Light(light_azimuth, light_elevation, softness, light_distance)
        obj = read_object(source, row_ref, predictions, fields)
        photo = read_photo(bgp)
        bc = background_camera(photo, camera_json=camera_json, horizon=hz, vfov_deg=vfov,
                               checkpoint=checkpoint, camera_height=camera_height,
                               device=device, source=str(bgp))
        res = run_compose(obj, photo, bc.camera, (u, v), height_px=height_px, scale=scale,
                          yaw_deg=yaw, light=light, samples=samples, shadow_opacity=shadow_opacity,
                          supersample=supersample, seed=seed, background_name=str(bgp))
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise click.ClickException(str(e.args[0] if e.args else e).strip("'\"")) from None
    H, W = photo.shape[:2]
    written = write_outputs(res, outp, debug_dir)
    pl = res.placement
    click.echo(f"object {obj.source}: camera {obj.camera_note}")
    click.echo(f"background {bgp} {W}x{H}: camera {bc.note}")
    click.echo(f"foot at ({u:g}, {v:g}) = ground ({pl.foot[0]:.3f}, {pl.foot[1]:.3f}, 0); scale "
               f"{pl.scale:.4g}, turn {pl.turn_deg:.1f}°; texture seen by the object's camera: "
               f"{res.coverage * 100:.1f}% (rest filled from the nearest seen texel)")
    if light is None:
        click.echo("no light given: no shadow cast")
    click.echo(", ".join(f"{k} {s * 1000:.0f} ms" for k, s in res.seconds.items()))
    click.echo("wrote " + ", ".join(written))
