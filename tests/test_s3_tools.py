"""`validate` and `stats` on a dataset in object storage (a moto S3 server on 127.0.0.1): options
checked before any download, the dataset named by its URL, not by the local copy it is read
through."""
import json

import pytest
from click.testing import CliRunner

from orgdata.cli import main
from test_s3 import _upload  # the moto server fixture `s3` is conftest.py's


@pytest.fixture(scope="module")
def uri(s3, embree_dataset):  # noqa: F811
    return _upload(s3, embree_dataset, "datasets/tools")


def test_stats_checks_its_options_before_any_download(uri, monkeypatch):
    import orgdata.dataset.remote as R

    calls = []
    real = R.local_view
    monkeypatch.setattr(R, "local_view", lambda *a, **k: calls.append(a) or real(*a, **k))
    r = CliRunner().invoke(main, ["stats", uri])
    assert r.exit_code == 2 and "--out-dir" in r.output and uri in r.output
    assert calls == []                                    # nothing was read from the bucket


def test_validate_and_stats_name_the_url(uri, tmp_path):
    r = CliRunner().invoke(main, ["validate", uri, "--quiet"])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith(f"orgdata validate {uri}: OK"), r.stdout
    assert ".views" not in r.stdout
    r = CliRunner().invoke(main, ["stats", uri, "--out-dir", str(tmp_path / "st"), "--no-plots"])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith(f"orgdata stats {uri}"), r.stdout
    r = CliRunner().invoke(main, ["stats", uri, "--out-dir", str(tmp_path / "st"), "--no-plots", "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["dataset"] == uri
