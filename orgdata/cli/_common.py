"""Options and errors shared by the commands (`render` and `plan` must compute the same plan).

One rule for every command's exit status (:data:`EXIT_STATUS`): 0 success; 1 the command ran and
found problems, or some items failed; 2 a usage or setup error, found before any expensive work.
Raise :class:`UsageProblem` / :class:`SetupFailed` (or click's own ``UsageError``) for 2, and
:class:`Problems` for 1.

The library's errors name Python parameters (``$vfov_deg``, :mod:`orgdata.errors`); the CLI says
them as its options through one table, :data:`OPTIONS` (:func:`say`)."""
from __future__ import annotations

import contextlib

import click

from ..errors import NamesParameters, in_words

#: Shown in `orgdata --help` and docs; every command follows it.
EXIT_STATUS = """\b
Exit status (every command):
  0  success
  1  the command ran and found problems, or some items failed
  2  usage or setup error (bad option, missing input, missing extra), found before any work"""

#: top-level module of an optional dependency → the extra that installs it
EXTRAS = {"torch": "train", "safetensors": "train", "bpy": "render",
          "dask": "cluster", "flask": "view", "werkzeug": "view", "jinja2": "view", "distributed": "cluster", "ray": "cluster", "submitit": "cluster",
          "embreex": None, "OpenEXR": None, "pyarrow": None, "trimesh": None, "rembg": None}


#: The option of each library parameter a message names, where it is not ``--`` + the parameter
#: with dashes (``height_px`` → ``--height-px``): :func:`say` reads a library error with these.
#: (No library message names ``stats --out-dir``: ``out_dir`` is the ``--out`` of predict.)
OPTIONS = {
    "vfov_deg": "--vfov", "camera_json": "--camera", "at_uv": "--at", "row_ref": "--row",
    "cameras": "--camera", "licenses": "--license", "mask_path": "--mask", "masks": "--mask",
    "masker": "--mask-model", "dst": "--out", "out_dir": "--out",
}


def option_of(parameter: str) -> str:
    """The command-line option that sets the library parameter ``parameter``."""
    return OPTIONS.get(parameter, "--" + parameter.replace("_", "-"))


def say(e: BaseException) -> str:
    """The one-line message of a library error in the CLI's words: the parameters a
    :class:`~orgdata.errors.NamesParameters` error names become options (:data:`OPTIONS`)."""
    if isinstance(e, NamesParameters):
        return e.say(option_of).strip()
    # KeyError's str() quotes its message
    return str(e.args[0] if isinstance(e, KeyError) and e.args else e).strip()


def say_text(text: str) -> str:
    """Library text (a summary, a note: not an error) in the CLI's words: each ``$parameter``
    it names becomes the option that sets it (:data:`OPTIONS`)."""
    return in_words(text, option_of)


def json_text(obj, indent: int | None = 1) -> str:
    """``obj`` as strict JSON (RFC 8259): NaN and ±inf, which ``json.dumps`` writes as bare
    ``NaN``/``Infinity`` that jq, JavaScript and most parsers refuse, become ``null``."""
    import json
    import math

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if hasattr(v, "item") and hasattr(v, "dtype"):  # numpy scalars
            return clean(v.item())
        return v

    return json.dumps(clean(obj), indent=indent, allow_nan=False)


def missing_extra_message(e: ImportError) -> str | None:
    """The one-line advice for an optional dependency that is missing or cannot load here, or
    None for any other module (a bug: its traceback is shown)."""
    if "requires NumPy 2" in str(e):  # pyarrow >= 26 beside numpy 1 (the render extra's numpy)
        return f"{e}: pip install 'pyarrow<26' (or numpy>=2 where bpy is not needed)"
    if not isinstance(e, ModuleNotFoundError):
        return None
    root = (e.name or "").split(".")[0]
    if root not in EXTRAS:
        return None
    extra = EXTRAS[root]
    if extra is None:
        how = "pip install rembg[cpu]" if root == "rembg" else f"pip install {root}"
        return f"this needs {root}, which is not installed here ({how})"
    return f"this needs the '{extra}' extra ({root} is not installed): pip install 'orgdata[{extra}]'"


#: Shown in `orgdata render --help` and docs/render.md.
RENDER_EXIT_CODES = """\b
Exit status:
  0  every planned object (of this slice) is done, or failed as `input` (a bad asset)
  1  some objects failed otherwise (timeout, crash, internal) or the run is incomplete
  2  usage or setup error (bad option or spec, another dataset in --out, no bpy,
     --device gpu without a GPU, a spec value Blender refuses, a full disk or a
     read-only --out or TMPDIR, another run holding these shards, a damaged
     manifest.json, an s3:// --out that cannot be reached or written): nothing
     was recorded against any object
  130, 143, 129  stopped by SIGINT (Ctrl-C), SIGTERM, SIGHUP: complete shards are
     committed, no process is left; rerun the same command to resume"""


class DatasetLocation(click.ParamType):
    """A dataset folder (which must exist) or an ``s3://bucket/prefix`` URI. A URI is read through
    a local view (:func:`orgdata.dataset.remote.local_view`: its manifest, plan, logs and shards,
    the shards from the shard cache), removed when the command ends: the command receives a local
    folder either way. :func:`remote_origin` gives the URI back for messages and output rules."""

    name = "DATASET"

    def convert(self, value, param, ctx):
        from ..dataset.remote import is_remote

        if not is_remote(str(value)):
            return click.Path(exists=True, file_okay=False).convert(value, param, ctx)
        import shutil

        from ..dataset.remote import local_view

        try:
            view = local_view(str(value))
        except (FileNotFoundError, ValueError) as e:
            raise UsageProblem(say(e)) from None
        except OSError as e:  # object storage refused or unreachable: the setup, not the data
            raise SetupFailed(f"{value}: cannot read it ({e})".replace("\n", " ")) from None
        if ctx is not None:
            ctx.call_on_close(lambda: shutil.rmtree(view, ignore_errors=True))
            ctx.meta.setdefault("orgdata.remote_views", {})[str(view)] = str(value)
        click.echo(f"{value}: reading a local copy in {view}", err=True)
        return str(view)


def remote_origin(path) -> str | None:
    """The ``s3://`` URI a :class:`DatasetLocation` argument was read from, None for a local one."""
    ctx = click.get_current_context(silent=True)
    return None if ctx is None else ctx.meta.get("orgdata.remote_views", {}).get(str(path))


def rerun_command() -> str:
    """This command line as the user can type it again (a stopped render or training resumes)."""
    import shlex
    import sys

    return shlex.join(["orgdata", *sys.argv[1:]])


class SetupFailed(click.ClickException):
    """A problem with the setup, not with an object: said once, exit status 2."""

    exit_code = 2


class UsageProblem(click.ClickException):
    """A usage problem found after parsing (a refused resume, no inputs): exit status 2."""

    exit_code = 2


class Problems(click.ClickException):
    """The command ran and found problems (or its items failed): exit status 1."""

    exit_code = 1


@contextlib.contextmanager
def usage_errors(*types: type[BaseException]):
    """Turn the expected errors of reading what the user named (``ValueError``, ``KeyError``,
    ``FileNotFoundError`` by default) into a :class:`UsageProblem` (exit 2, one message)."""
    try:
        yield
    except (types or (ValueError, KeyError, FileNotFoundError)) as e:
        raise UsageProblem(say(e)) from None


@contextlib.contextmanager
def problems(*types: type[BaseException]):
    """Like :func:`usage_errors` for the work itself: exit 1."""
    try:
        yield
    except (types or (ValueError, KeyError, FileNotFoundError)) as e:
        raise Problems(say(e)) from None


def _check_row_ref(ctx, param, value):
    if value is None:
        return None
    from ..dataset.reader import parse_row_ref

    try:
        parse_row_ref(value)
    except ValueError as e:
        raise click.BadParameter(str(e), ctx, param) from None
    return value


def row_option(help: str = "OBJECT_ID:VIEW of the view (`orgdata ls DATASET_DIR` lists them).",
               required: bool = False):
    """``--row OBJECT_ID:VIEW``, checked when the command line is parsed (a malformed one is a
    usage error before anything loads)."""
    return click.option("--row", "row_ref", default=None, required=required, callback=_check_row_ref,
                        metavar="OBJECT_ID:VIEW", help=help)


def plan_options(f):
    """INPUTS or --objects (with --id-from, --license, --up-axis), --out, --spec, --views, --seed,
    --limit, --renderer."""
    decorators = [
        click.argument("inputs", nargs=-1, required=False, type=click.Path(exists=True)),
        click.option("--objects", "objects", default=None, type=click.Path(dir_okay=False),
                     help="Object table (CSV, JSONL or Parquet; one row per object with a 'path') "
                          "instead of INPUTS: see `From Objaverse to a training set` in docs/render.md."),
        click.option("--id-from", "id_from", default="auto", show_default=True, metavar="auto|stem|path|COLUMN",
                     help="With --objects: object ids from the object_id/uid/sha256 column (auto), the "
                          "file name without extension (stem: Objaverse 1.0's glbs/*/<uid>.glb), the path "
                          "as written, or a named column."),
        click.option("--license", "licenses", default=None, metavar="IDS",
                     help="With --objects: keep only these licences, comma-separated ids in any spelling "
                          "or patterns (cc-by-4.0,cc0-1.0 or 'cc-by-*')."),
        click.option("--up-axis", "up_axis", type=click.Choice(["auto", "y", "z"]), default="auto",
                     show_default=True,
                     help="Up axis of the files: auto = the file's own where it states one (FBX, USD, "
                          "Collada headers), else y; y or z override the files' headers (a table's "
                          "up_axis wins). glTF is always Y-up. Part of the dataset's identity."),
        click.option("--out", "out", required=True, type=click.Path(file_okay=False),
                     help="Dataset directory."),
        click.option("--spec", "spec_path", default="preview", show_default=True,
                     help="Render spec: a TOML file, or a built-in name (paper, preview, test; "
                          "`orgdata spec NAME` prints one to copy)."),
        click.option("--views", type=click.IntRange(min=1), default=None,
                     help="Views per object (overrides the spec; part of the dataset's identity)."),
        click.option("--seed", type=int, default=0, show_default=True,
                     help="Global seed of the camera/light sampler."),
        click.option("--limit", type=click.IntRange(min=1), default=None,
                     help="Only the first N objects (sorted by id)."),
        click.option("--renderer", type=click.Choice(["blender", "embree"]), default="blender",
                     show_default=True,
                     help="blender = Cycles RGB; embree = no Blender, shaded RGB (labels identical in kind)."),
    ]
    for d in reversed(decorators):
        f = d(f)
    return f


def slice_options(f):
    """--slice-index / --num-slices; the older names --shard-index / --num-shards still work
    (hidden aliases). The function receives ``slice_index`` and ``num_slices``."""
    import functools

    @functools.wraps(f)
    def wrapper(*args, slice_index, num_slices, shard_index_alias, num_shards_alias, **kw):
        for new, old, name in ((slice_index, shard_index_alias, "slice-index"),
                               (num_slices, num_shards_alias, "num-slices")):
            if new is not None and old is not None and new != old:
                raise click.UsageError(f"--{name} given twice with different values")
        slice_index = slice_index if slice_index is not None else shard_index_alias
        num_slices = num_slices if num_slices is not None else num_shards_alias
        if (slice_index is None) != (num_slices is None):
            raise click.UsageError("--slice-index and --num-slices go together")
        if slice_index is not None and slice_index >= num_slices:
            raise click.UsageError(f"--slice-index {slice_index} must be below --num-slices {num_slices}")
        return f(*args, slice_index=slice_index, num_slices=num_slices, **kw)

    decorators = [
        click.option("--slice-index", "slice_index", type=click.IntRange(min=0), default=None,
                     help="Render only this slice of the plan (0-based; with --num-slices)."),
        click.option("--num-slices", "num_slices", type=click.IntRange(min=1), default=None,
                     help="Number of slices the plan is cut into (slice I renders the shards s with s % N == I)."),
        click.option("--shard-index", "shard_index_alias", type=click.IntRange(min=0), default=None, hidden=True),
        click.option("--num-shards", "num_shards_alias", type=click.IntRange(min=1), default=None, hidden=True),
    ]
    for d in reversed(decorators):
        wrapper = d(wrapper)
    return wrapper


def resolve_objects(inputs, objects, id_from, licenses, up_axis, renderer=None):
    """The assets of `render`/`plan` (one function, so both compute the same plan), a note and
    the files left out (formats ``renderer`` does not read among them); bad arguments or tables
    are a UsageProblem (exit 2)."""
    from ..meshes import left_out_lines
    from ..meshes.formats import suffixes_read_by
    from ..pipeline.objects import select_assets

    wanted = [x.strip() for x in licenses.split(",") if x.strip()] if licenses else None
    try:
        assets, note, left_out = select_assets(list(inputs), objects, id_from, wanted, up_axis, renderer)
        note = say_text(note) if note else note
    except (FileNotFoundError, ValueError) as e:
        raise UsageProblem(say(e)) from None
    if not assets:
        where = objects or ", ".join(inputs)
        if objects:
            held = f"; left out: {'; '.join(left_out_lines(left_out))}" if left_out else ""
            raise UsageProblem(f"no objects to render in {where}" + (f" ({note})" if note else "") + held)
        # one line, like every usage error: what the folder holds instead, by suffix
        held = f"; left out: {'; '.join(left_out_lines(left_out))}" if left_out else ""
        raise UsageProblem(f"no {'/'.join(suffixes_read_by(renderer))} files under {where}{held}")
    return assets, note, left_out
