"""`orgdata preview --out` into a folder that does not exist: exit 2, said before any work, and
the folder is not created."""
from click.testing import CliRunner

from orgdata.cli import main


def test_preview_does_not_create_the_folder_of_its_out(embree_dataset, tmp_path):
    out = tmp_path / "nonexistent" / "dir" / "x.png"
    r = CliRunner().invoke(main, ["preview", str(embree_dataset), "--out", str(out)])
    assert r.exit_code == 2, r.output
    assert f"the folder {out.parent} does not exist" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "nonexistent").exists()
    r = CliRunner().invoke(main, ["preview", str(embree_dataset), "--out", str(tmp_path / "x.png"), "--rows", "1"])
    assert r.exit_code == 0 and (tmp_path / "x.png").is_file(), r.output
