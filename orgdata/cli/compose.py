"""``orgdata compose``: put an object into a photo, in the photo's perspective, with its shadow."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import click

from ._common import say, row_option, usage_errors


def _numbers(option: str, text: str, n: int) -> list[str]:
    """``n`` comma-separated numbers (each may end in ``%``), checked for form only."""
    parts = [x.strip() for x in str(text).split(",")]
    ok = len(parts) == n
    for x in parts if ok else ():
        try:
            f = float(x[:-1] if x.endswith("%") else x)
        except ValueError:
            ok = False
            break
        ok = ok and f == f and abs(f) != float("inf")
    if not ok:
        names = {2: "U,V", 4: "U1,V1,U2,V2"}[n]
        raise click.UsageError(f"{option} {text!r}: give {names} ({n} numbers, comma-separated; "
                               "pixels, or percent of the image's width and height like 50%,80%)")
    return parts


def _pixels(parts: list[str], width: int, height: int) -> list[float]:
    """Pixel coordinates of ``U,V[,U,V]`` where ``P%`` is that share of the image's width (U) or
    height (V), measured from its top-left corner (0% and 100% are the outer edges)."""
    out = []
    for i, x in enumerate(parts):
        extent = width if i % 2 == 0 else height
        out.append(float(x[:-1]) / 100.0 * extent - 0.5 if x.endswith("%") else float(x))
    return out


def _height(text: str | None) -> tuple[float, bool] | None:
    if text is None:
        return None
    t = text.strip()
    try:
        v = float(t[:-1] if t.endswith("%") else t)
    except ValueError:
        raise click.UsageError(f"--height-px {text!r}: give pixels (250) or percent of the image's "
                               "height (30%)") from None
    if not v > 0 or v == float("inf"):
        raise click.UsageError(f"--height-px must be > 0, got {text}")
    return v, t.endswith("%")


@click.command(name="compose")
@click.argument("source", type=click.Path(exists=True))
@row_option("With a DATASET_DIR (or with --predictions): the view OBJECT_ID:VIEW "
            "(`orgdata ls DATASET_DIR` lists them).")
@click.option("--predictions", type=click.Path(exists=True, file_okay=False), default=None,
              help="Prediction shard set of `orgdata predict`: the object's pixel heights and fields "
                   "(camera recovered from the fields).")
@click.option("--fields", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With an IMAGE: EXR with ph_front, ph_back, latitude, up_x, up_y[, mask].")
@click.option("--background", required=True, type=click.Path(exists=True, dir_okay=False),
              help="The photo to put the object into.")
@click.option("--at", "at", required=True,
              help="U,V: background pixel (column, row) where the object's foot stands; each may be a "
                   "percentage of the photo's width/height, e.g. 50%,85% (any photo size).")
@click.option("--out", required=True, type=click.Path(dir_okay=False),
              help="The composite (PNG, JPEG, ... by suffix), the background's size.")
@click.option("--camera", "camera_json", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Background camera JSON: vfov_deg, pitch_deg, roll_deg, or K and R.")
@click.option("--horizon", default=None,
              help="U1,V1,U2,V2: two points on the background's horizon line (with --vfov); pixels or "
                   "percentages like --at.")
@click.option("--vfov", type=float, default=None, help="With --horizon: vertical field of view, degrees.")
@click.option("--checkpoint", type=click.Path(exists=True), default=None,
              help="Background camera from the ORG network's fields predicted on the photo "
                   "(a run directory or .safetensors; needs the 'train' extra).")
@click.option("--device", default="cpu", show_default=True, help="With --checkpoint: torch device.")
@click.option("--camera-height", type=float, default=None,
              help="Background camera height above the ground in metres (default 1: scale-free).")
@click.option("--height-px", "height_px", default=None,
              help="The object's image height at that spot, pixels (along the image's up direction), "
                   "or a percentage of the photo's height (30%).")
@click.option("--scale", type=float, default=None,
              help="Size factor: 1 = as large, relative to the camera's height, as in the object's "
                   "own photo (default when --height-px is not given).")
@click.option("--yaw", type=float, default=0.0, show_default=True,
              help="Turn the object about the vertical, degrees, clockwise seen from above "
                   "(0: the background camera sees the side the object's camera saw).")
@click.option("--light-azimuth", type=float, default=None,
              help="Light azimuth, degrees from the camera's heading (the same meaning as in "
                   "`orgdata shadow`): 0 = the light is straight ahead of the camera, behind the "
                   "object (its shadow comes toward the viewer); 90 = to the right; 180 = behind "
                   "the camera.")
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
    from ..compose.camera import check_camera_sources
    from ..compose.compose import check_suffix
    from ..shadow import Light

    # --- checks that need no computation -------------------------------------------------------
    if (light_azimuth is None) != (light_elevation is None):
        raise click.UsageError("give --light-azimuth and --light-elevation together (or neither: "
                               "no shadow)")
    try:
        check_camera_sources(camera_json, horizon, vfov, checkpoint)
    except ValueError as e:
        raise click.UsageError(say(e)) from None
    height = _height(height_px)
    if height is not None and scale is not None:
        raise click.UsageError("give --height-px or --scale, not both")
    at_parts = _numbers("--at", at, 2)
    hz_parts = _numbers("--horizon", horizon, 4) if horizon is not None else None
    outp, bgp = Path(out), Path(background)
    protected = [bgp, Path(source)] + ([Path(fields)] if fields else [])
    if any(outp.resolve() == p.resolve() for p in protected):
        raise click.UsageError(f"--out {out} would overwrite an input: write the composite elsewhere")
    if debug_dir is not None and Path(debug_dir).exists() and not Path(debug_dir).is_dir():
        raise click.UsageError(f"--debug {debug_dir}: exists and is not a directory")
    from ..compose.placement import check_in_image

    with usage_errors():
        check_suffix(outp)
        light = None
        if light_azimuth is not None:
            light = Light(light_azimuth, light_elevation, softness, light_distance)
        # The photo first (cheap): --at is checked against its size before anything loads.
        photo = read_photo(bgp)
        H, W = photo.shape[:2]
        u, v = _pixels(at_parts, W, H)
        hz = _pixels(hz_parts, W, H) if hz_parts is not None else None
        check_in_image(u, v, W, H, str(bgp))
        if height is not None:
            height_px = height[0] / 100.0 * H if height[1] else height[0]
        if checkpoint is not None:  # only the network needs torch
            from ..model.infer import resolve_device

            device = resolve_device(device)
        obj = read_object(source, row_ref, predictions, fields)
        bc = background_camera(photo, camera_json=camera_json, horizon=hz, vfov_deg=vfov,
                               checkpoint=checkpoint, camera_height=camera_height,
                               device=device, source=str(bgp))
        if light is not None:  # camera-relative azimuth → the background's ground frame
            light = dataclasses.replace(light, azimuth_deg=bc.camera.yaw_deg + light_azimuth)
        res = run_compose(obj, photo, bc.camera, (u, v), height_px=height_px, scale=scale,
                          yaw_deg=yaw, light=light, samples=samples, shadow_opacity=shadow_opacity,
                          supersample=supersample, seed=seed, background_name=str(bgp))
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
