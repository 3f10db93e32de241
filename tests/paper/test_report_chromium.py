"""report.html opened in headless Chromium: every figure decodes, the tables are there."""

from __future__ import annotations

import io
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from servofunnel.experiments.build import list_experiments
from servofunnel.paper.reproduce import reproduce

CHROMIUM = shutil.which("chromium") or (
    "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None
)

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium not installed (Debian: apt-get install -y chromium)"
)

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    reproduce(
        out,
        jobs=2,
        sensitivity=True,
        sensitivity_grid={"cutoff_hz": (50.0,)},
        progress=False,
        stream=io.StringIO(),
    )
    return out / "report.html"


def _chromium(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / "profile"
    profile.mkdir(exist_ok=True)
    return subprocess.run(
        [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_every_image_renders_and_tables_are_present(report, tmp_path):
    n_img = report.read_text().count("<img ")
    proc = _chromium(tmp_path, "--virtual-time-budget=5000", "--dump-dom", report.as_uri())
    dom = proc.stdout
    assert "<body" in dom, proc.stderr[-2000:]
    body = re.search(r"<body[^>]*>", dom).group(0)
    assert 'data-images-ok="true"' in body, body
    assert f'data-images="{n_img}"' in body and n_img >= 9
    for tid in ("comparison", "metrics", "bench", "sensitivity", "sensitivity-ranges"):
        assert re.search(rf'<table id="{tid}"', dom), tid
    comparison = dom[dom.index('<table id="comparison"') :]
    comparison = comparison[: comparison.index("</table>")]
    assert comparison.count("<tr>") == 3 and comparison.count("<td") == 6
    metrics = dom[dom.index('<table id="metrics"') :]
    metrics = metrics[: metrics.index("</table>")]
    assert metrics.count("<tr>") == 1 + len(list_experiments())


def test_a_broken_image_is_detected(report, tmp_path):
    # the check itself can fail: corrupt one embedded figure and the flag turns false
    html = report.read_text()
    broken = re.sub(
        r'src="data:image/png;base64,[A-Za-z0-9+/=]{200}',
        'src="data:image/png;base64,AAAA',
        html,
        count=1,
    )
    assert broken != html
    page = tmp_path / "broken.html"
    page.write_text(broken)
    dom = _chromium(tmp_path, "--virtual-time-budget=5000", "--dump-dom", page.as_uri()).stdout
    body = re.search(r"<body[^>]*>", dom).group(0)
    assert 'data-images-ok="false"' in body


def test_screenshot_is_not_blank(report, tmp_path):
    shot = tmp_path / "shot.png"
    _chromium(
        tmp_path,
        "--virtual-time-budget=3000",
        f"--screenshot={shot}",
        "--window-size=1200,900",
        report.as_uri(),
    )
    assert shot.is_file() and shot.stat().st_size > 10_000
