"""`quovla report` pages opened in headless Chromium (Debian's package), over the DevTools
protocol: the fixtures' frame dataset, chunk dataset and a short training run on them each
render with no exception, console error or log error, and every image loads (complete, with a
natural width), also when the .html file is read alone, away from its PNG folder.

The binary is $QUOVLA_BIN (default target/debug/quovla), Chromium $QUOVLA_CHROMIUM or
`chromium` on PATH; either missing skips, or fails when CI is set. With
$QUOVLA_REPORT_SCREENSHOT set, the frame dataset's page is also saved there as a PNG
(docs/report-fixtures.png is made so: `make report-screenshot`).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from cdp import Browser, find_chromium

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "fixtures"


def in_ci() -> bool:
    return os.environ.get("CI", "") not in ("", "0", "false", "no")


def need(what: str, found):
    if found:
        return found
    msg = f"{what} not found"
    if in_ci():
        pytest.fail(msg + " -- CI is set, so this is an error, not a skip", pytrace=False)
    pytest.skip(msg)


def quovla_bin() -> Path:
    raw = Path(os.environ.get("QUOVLA_BIN", "target/debug/quovla"))
    path = raw if raw.is_absolute() else REPO / raw
    return need(f"the quovla binary at {path} (cargo build -p quovla)", path if path.is_file() else None)


def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    cmd = [str(quovla_bin()), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO)
    if proc.returncode != 0:
        pytest.fail(f"`{' '.join(cmd)}` exited {proc.returncode}:\n{proc.stderr[-4000:]}", pytrace=False)
    return proc


@pytest.fixture(scope="session")
def chromium() -> str:
    return need("chromium (apt-get install chromium)", find_chromium())


@pytest.fixture(scope="session")
def browser(chromium):
    with Browser(chromium) as b:
        yield b


@pytest.fixture(scope="session")
def made(tmp_path_factory) -> dict[str, Path]:
    """The fixtures converted, chunked, and trained on for a few steps (what `make demo` makes,
    smaller)."""
    root = tmp_path_factory.mktemp("report")
    frames, chunks, train = root / "fixtures-dataset", root / "fixtures-chunks", root / "demo-run"
    run("convert", "--config", str(FIXTURES / "convert.toml"), "--output", str(frames), "--quiet", str(FIXTURES))
    run("chunk", str(frames), "--output", str(chunks))
    config = root / "train.toml"
    config.write_text(
        f'dataset = "{chunks}"\noutput = "{train}"\npreset = "tiny"\nsteps = 12\nbatch_size = 4\n'
        'seed = 0\nlog_every = 2\nprompt_format = "plain"\nmax_token_len = 32\npatch_size = 16\n'
        "[optimizer]\nlr = 1e-3\n[schedule]\nwarmup_steps = 2\ndecay_steps = 12\ndecay_lr = 1e-4\n"
        "[checkpoint]\nevery = 12\nkeep = 1\n[validation]\nevery = 6\nbatches = 1\n"
    )
    run("train", "--config", str(config), "--quiet")
    return {"frames": frames, "chunks": chunks, "run": train}


def check_page(browser: Browser, html: Path, pictures: int, **kw):
    result = browser.open(html.resolve().as_uri(), **kw)
    assert result.errors == [], f"{html}: the page reported errors: {result.errors}"
    assert len(result.images) == pictures, (html, result.images)
    bad = [i for i in result.images if not i["complete"] or i["naturalWidth"] <= 0]
    assert not bad, f"{html}: images that did not load: {bad}"
    assert all(i["src"].startswith("data:image/png;base64,") for i in result.images)
    assert result.info["title"].startswith("quovla report"), result.info
    return result


def test_the_page_check_catches_errors_and_broken_images(browser, tmp_path):
    """The checker itself: a page with an exception, a console error and a broken image fails it."""
    page = tmp_path / "bad.html"
    page.write_text(
        "<!DOCTYPE html><html><head><title>bad</title></head><body>"
        '<img src="data:image/png;base64,AAAA" alt="broken">'
        '<img src="missing.png" alt="absent">'
        "<script>console.error('boom'); throw new Error('thrown');</script></body></html>"
    )
    result = browser.open(page.as_uri())
    text = "\n".join(result.errors)
    assert "console.error: boom" in text, text
    assert "thrown" in text, text
    assert [i["naturalWidth"] for i in result.images] == [0, 0], result.images


@pytest.mark.parametrize("kind,sections", [("frames", 6), ("chunks", 6), ("run", 5)])
def test_reports_render_in_chromium_with_every_image(browser, made, tmp_path, kind, sections):
    src = made[kind]
    html = tmp_path / f"{src.name}-report.html"
    out = run("report", str(src), "--output", str(html)).stdout
    assert str(html) in out, out
    pngs = sorted((tmp_path / f"{src.name}-report_files").glob("*.png"))
    assert pngs, "no PNG written beside the page"
    shot = None
    if kind == "frames" and os.environ.get("QUOVLA_REPORT_SCREENSHOT"):
        shot = Path(os.environ["QUOVLA_REPORT_SCREENSHOT"])
        if not shot.is_absolute():
            shot = REPO / shot
    elif kind == "frames":
        shot = tmp_path / "shot.png"
    result = check_page(browser, html, len(pngs), screenshot=shot)
    assert result.info["sections"] >= sections, result.info
    if shot is not None:
        size = shot.stat().st_size
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert 10_000 < size < 500_000, f"screenshot of {size} bytes"

    # Self-contained: the page alone, away from its PNG folder, shows every picture too.
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(html, alone / html.name)
    check_page(browser, alone / html.name, len(pngs))


def test_the_default_output_is_named_after_the_folder_in_the_current_one(made, tmp_path):
    proc = subprocess.run([str(quovla_bin()), "report", str(made["run"])], capture_output=True,
                          text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "demo-run-report.html").is_file()
    assert (tmp_path / "demo-run-report_files" / "loss.png").is_file()


def test_a_folder_that_is_nothing_known_is_refused(tmp_path):
    proc = subprocess.run([str(quovla_bin()), "report", str(tmp_path)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 1
    assert "not a frame dataset (meta/info.json), a chunk dataset" in proc.stderr, proc.stderr
    assert not list(tmp_path.iterdir())
