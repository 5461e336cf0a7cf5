"""The Gradio demo: served on 127.0.0.1 and driven through gradio_client; attention overlays; the vote book."""

from __future__ import annotations

import csv
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

import aonet
from aonet.config import get_config
from aonet.demo import (
    Reconstructions,
    ResultFiles,
    UserStudy,
    VoteBook,
    attention_overlay,
    build_demo,
    demo_labels,
    heat_overlay,
    launch,
)
from aonet.errors import AonetError
from aonet.reconstruct import Reconstructor

FAST = {"resolution0": 8, "upsampling_steps": 1}


def photo(colour=(200, 30, 30)) -> np.ndarray:
    a = np.full((120, 100, 3), 255, np.uint8)
    a[20:100, 30:70] = colour
    return a


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for name, preset in (("plain", "tiny"), ("attn", "tiny+attn12")):
        torch.manual_seed(0)
        model = aonet.build_model(preset)
        if name == "attn":
            for block in model.encoder.attention.values():
                block.gamma.data.fill_(0.5)
        aonet.save_model(model, root / name, config=get_config(preset))
        out[name] = root / name
    return out


@pytest.fixture(scope="module")
def server(runs, tmp_path_factory):
    from gradio_client import Client

    root = tmp_path_factory.mktemp("demo")
    examples = []
    for i, colour in enumerate(((200, 30, 30), (30, 30, 200))):
        examples.append(root / f"example{i}.png")
        Image.fromarray(photo(colour)).save(examples[-1])
    a = Reconstructor.from_run(runs["plain"], device="cpu", extract=FAST)
    b = Reconstructor.from_run(runs["attn"], device="cpu", extract=FAST)
    demo = build_demo(
        a,
        compare=b,
        labels=("no attention", "attention 1-2"),
        examples=examples,
        votes_path=root / "votes.csv",
        max_upload_mb=0.05,
        work_dir=root / "work",
    )
    url = launch(demo, host="127.0.0.1", port=free_port(), block=False, max_upload_mb=5)
    try:
        yield Client(url, verbose=False), root
    finally:
        demo.close()


def test_reconstruct_endpoint_returns_meshes(server, tmp_path):
    from gradio_client import handle_file

    client, _ = server
    Image.fromarray(photo()).save(tmp_path / "chair.png")
    view, download, view_b, download_b, framed, overlay, details = client.predict(
        handle_file(str(tmp_path / "chair.png")), "auto", api_name="/reconstruct"
    )
    for path in (view, download, view_b, download_b):
        assert len(trimesh.load(path, force="mesh").faces) > 0
    assert view.endswith(".glb") and download.endswith(".obj")
    assert np.asarray(Image.open(framed)).shape[:2] == (64, 64)
    assert np.asarray(Image.open(overlay)).shape[:2] == (64, 128)  # two attention blocks side by side
    assert "no attention" in details and "attention 1-2" in details and "encode" in details


def test_errors_are_reported_and_the_app_keeps_serving(server, tmp_path, capfd):
    from gradio_client import handle_file

    client, _ = server
    capfd.readouterr()
    (tmp_path / "broken.png").write_bytes(b"definitely not a png")
    with pytest.raises(Exception, match=r"broken\.png: not an image"):
        client.predict(handle_file(str(tmp_path / "broken.png")), "auto", api_name="/reconstruct")
    big = np.random.default_rng(0).integers(0, 256, (200, 200, 3), dtype=np.uint8)
    Image.fromarray(big).save(tmp_path / "big.png")  # ~120 kB > the 0.05 MB limit of this demo
    with pytest.raises(Exception, match="upload limit"):
        client.predict(handle_file(str(tmp_path / "big.png")), "auto", api_name="/reconstruct")
    assert "Traceback" not in capfd.readouterr().err  # bad input is the user's error, not logged as a crash
    Image.fromarray(photo()).save(tmp_path / "ok.png")
    view = client.predict(handle_file(str(tmp_path / "ok.png")), "auto", api_name="/reconstruct")[0]
    assert len(trimesh.load(view, force="mesh").faces) > 0


def test_user_study_one_vote_per_pair(server):
    from gradio_client import Client

    client, root = server
    # gr.State lives on the server, per session: a Client keeps one session across calls
    image, left, right, status = client.predict(api_name="/next_pair")
    assert "Pair 1 of 2" in status and Image.open(image).size == (100, 120)
    assert (
        len(trimesh.load(left, force="mesh").faces) > 0 and len(trimesh.load(right, force="mesh").faces) > 0
    )
    *_, status, tally = client.predict(api_name="/vote_left")
    assert "Pair 2 of 2" in status and "1 vote(s)" in tally
    *_, status, tally = client.predict(api_name="/vote_right")
    assert "all 2 pairs" in status and "2 vote(s)" in tally
    with pytest.raises(Exception, match="No pair to vote on"):
        client.predict(api_name="/vote_left")
    rows = list(csv.DictReader(open(root / "votes.csv")))
    assert len(rows) == 2 and rows[0]["pair"] != rows[1]["pair"] and rows[0]["session"] == rows[1]["session"]
    assert {rows[0]["left"], rows[0]["right"]} == {"no attention", "attention 1-2"}
    assert rows[0]["choice"] == rows[0]["left"] and rows[1]["choice"] == rows[1]["right"]
    # a new session may vote again
    other = Client(client.src, verbose=False)
    assert "Pair 1 of 2" in other.predict(api_name="/next_pair")[3]
    other.predict(api_name="/vote_left")
    rows = list(csv.DictReader(open(root / "votes.csv")))
    assert len(rows) == 3 and rows[2]["session"] != rows[0]["session"]


def test_compile_warms_up_before_serving(runs, tmp_path, monkeypatch):
    """With ExtractOptions(compile=True) the app reconstructs one example while it is built (so the first visitor
    does not wait for the compiler); here torch.compile is unusable, so the warm-up must fall back quietly."""
    from aonet.models import folded as D

    monkeypatch.setattr(D, "_COMPILED", {"failed": "test: no compiler"})
    Image.fromarray(photo()).save(tmp_path / "example.png")
    rec = Reconstructor.from_run(runs["plain"], device="cpu", extract={**FAST, "compile": True})
    seen = []
    monkeypatch.setattr(
        rec, "run", lambda image, **kw: seen.append(Path(image).name) or Reconstructor.run(rec, image, **kw)
    )
    build_demo(
        rec, examples=[tmp_path / "example.png"], votes_path=tmp_path / "v.csv", work_dir=tmp_path / "w"
    )
    assert seen == ["example.png"]


def test_attention_overlay(runs):
    model = aonet.load_model(runs["attn"])
    image = torch.rand(3, 64, 64)
    out = attention_overlay(model, image)
    assert out.shape == (64, 128, 3) and out.dtype == np.uint8
    assert attention_overlay(aonet.load_model(runs["plain"]), image) is None
    heat = heat_overlay(np.zeros((4, 4, 3)), np.linspace(0, 1, 16).reshape(4, 4))
    assert heat[0, 0].sum() < heat[-1, -1].sum()


def test_vote_book(tmp_path):
    book = VoteBook(tmp_path / "v" / "votes.csv")
    assert book.tally() == {} and book.tally_markdown() == "No votes yet."
    book.append("s1", "a.png", "A", "B", "A")
    book.append("s1", "b.png", "B", "A", "A")
    book.append("s2", "a.png", "A", "B", "B")
    assert book.tally() == {"A": 2, "B": 1}
    assert "| A | 2 | 67% |" in book.tally_markdown()


def test_user_study_state_machine_without_a_server(tmp_path):
    """The study's state machine alone: one vote per pair and session, the vote recorded for the side's model,
    pairs and sides reproducible from the session id, both sides shown about equally often, each mesh made once."""
    made = []

    def mesh(label, image):
        made.append((label, image))
        return f"{label}:{image}"

    votes = VoteBook(tmp_path / "votes.csv")
    study = UserStudy(["a.png", "b.png"], ("A", "B"), votes, mesh)
    with pytest.raises(AonetError, match="No pair to vote on"):
        study.vote_left({})
    image, left, right, status, s1 = study.next_pair(None)
    assert "Pair 1 of 2" in status and image == s1["current"] in ("a.png", "b.png")
    assert {s1["left"], s1["right"]} == {"A", "B"} and (left, right) == (
        f"{s1['left']}:{image}",
        f"{s1['right']}:{image}",
    )
    assert study.next_pair({"session": s1["session"]})[:4] == (
        image,
        left,
        right,
        status,
    )  # same session: same draw
    with pytest.raises(AonetError, match="vote must be"):
        study.vote("up", s1)
    *shown, status, s2, tally = study.vote_left(s1)
    assert (
        "Pair 2 of 2" in status and "1 vote(s)" in tally and s2["voted"] == [image] and s2["current"] != image
    )
    assert s1["current"] == image and "voted" not in s1  # the caller's state is not changed
    with pytest.raises(AonetError, match="already voted"):
        study.vote_right(dict(s2, current=image))
    *_, status, s3, tally = study.vote_right(s2)
    assert "all 2 pairs" in status and s3["current"] is None and "2 vote(s)" in tally
    assert study.next_pair(s3)[:3] == (None, None, None)
    rows = list(csv.DictReader(open(tmp_path / "votes.csv")))
    assert [(r["pair"], r["choice"]) for r in rows] == [(image, s1["left"]), (s2["current"], s2["right"])]
    assert len({r["session"] for r in rows}) == 1
    assert sorted(made) == sorted(
        {(label, p) for label in "AB" for p in ("a.png", "b.png")}
    )  # made once each
    lefts = [study.next_pair({"session": f"s{i}"})[4]["left"] for i in range(400)]
    assert 150 < lefts.count("A") < 250  # shuffled: binomial(400, 1/2) is in (150, 250) but for p ~ 1e-6
    assert len(made) == 4  # every later session reused the cached meshes
    one = UserStudy(["a.png"], demo_labels(("only", None), None), votes, mesh)
    assert one.labels == ("only", None) and "needs two models" in one.next_pair({})[3]
    assert demo_labels(("x", "x"), object()) == ("A: x", "B: x") and demo_labels((None, None), object()) == (
        "model A",
        "model B",
    )


def test_reconstruct_handler_without_a_server(runs, tmp_path):
    """`Reconstructions` alone: the seven outputs of a request, user errors as AonetError naming the file, and a
    failed request leaves no file behind."""
    a = Reconstructor.from_run(runs["plain"], device="cpu", extract=FAST)
    b = Reconstructor.from_run(runs["attn"], device="cpu", extract=FAST)
    results = ResultFiles(tmp_path / "work", 4, own_folder=False)
    handlers = Reconstructions(a, b, ("plain", "attn"), results, max_upload_mb=0.05)
    with pytest.raises(AonetError, match="Upload an image"):
        handlers.reconstruct(None)
    (tmp_path / "broken.png").write_bytes(b"definitely not a png")
    with pytest.raises(AonetError, match=r"broken\.png: not an image"):
        handlers.reconstruct(str(tmp_path / "broken.png"))
    with pytest.raises(AonetError, match=r"broken\.png: not an image"):
        handlers.show_upload(str(tmp_path / "broken.png"))
    with pytest.raises(AonetError, match="No such file"):
        handlers.reconstruct(str(tmp_path / "missing.png"))
    assert not list((tmp_path / "work").iterdir())
    Image.fromarray(photo()).save(tmp_path / "chair.png")
    view, download, view_b, download_b, framed, overlay, details = handlers.reconstruct(
        str(tmp_path / "chair.png")
    )
    assert view.endswith(".glb") and download.endswith(".obj") and view_b.endswith(".glb")
    assert np.asarray(Image.open(overlay)).shape[:2] == (64, 128) and "plain" in details and "attn" in details
    assert handlers.show_upload(str(tmp_path / "chair.png")).shape == (120, 100, 4)
    assert handlers.show_upload(None) is None
    study_mesh = handlers.study_mesh("attn", str(tmp_path / "chair.png"))
    assert len(trimesh.load(study_mesh, force="mesh").faces) > 0
    results.close()
    assert not [p for p in (tmp_path / "work").rglob("*") if p.is_file()]


BROWSER_JS = r"""
const { chromium } = require(process.env.PLAYWRIGHT_CORE || 'playwright-core');
(async () => {
  const [url, image, shot] = process.argv.slice(2);
  const browser = await chromium.launch({ executablePath: process.env.CHROMIUM || '/usr/bin/chromium', headless: true,
    args: ['--no-sandbox', '--disable-gpu', '--enable-unsafe-swiftshader', '--disable-background-networking',
           '--disable-component-update', '--disable-sync', '--no-first-run'] });
  const page = await browser.newPage({ viewport: { width: 1400, height: 1000 } });
  await page.goto(url, { waitUntil: 'load', timeout: 120000 });
  await page.getByRole('button', { name: 'Reconstruct', exact: true }).waitFor({ timeout: 120000 });
  await page.locator('input[type=file]').first().setInputFiles(image);
  await page.waitForTimeout(1500);
  await page.getByRole('button', { name: 'Reconstruct', exact: true }).click();
  await page.waitForFunction(() => document.body.innerText.includes('faces,'), null, { timeout: 180000 });
  await page.waitForTimeout(4000);  // let the WebGL viewers draw
  await page.screenshot({ path: shot, fullPage: true });
  console.log(JSON.stringify({ canvases: await page.locator('canvas').count(),
                               text: (await page.innerText('body')).slice(0, 4000) }));
  await browser.close();
})().catch((e) => { console.error(e); process.exit(1); });
"""


@pytest.mark.slow
def test_browser_screenshot(runs, tmp_path):
    """Headless Chromium loads the demo, uploads an image, reconstructs, and saves a screenshot.

    Needs Debian's chromium, node and the npm package playwright-core (set PLAYWRIGHT_CORE to its folder if it
    is not installed where node finds it). The screenshot is left at $AONET_SCREENSHOT (or tmp_path).
    """
    import json
    import os
    import shutil
    import subprocess

    if not (shutil.which("node") and os.path.exists(os.environ.get("CHROMIUM", "/usr/bin/chromium"))):
        pytest.skip("needs node and chromium")
    script = tmp_path / "drive.js"
    script.write_text(BROWSER_JS)
    Image.fromarray(photo()).save(tmp_path / "photo.png")
    a = Reconstructor.from_run(os.environ.get("AONET_DEMO_RUN", runs["plain"]), device="cpu")
    b = Reconstructor.from_run(os.environ.get("AONET_DEMO_COMPARE", runs["attn"]), device="cpu")
    demo = build_demo(
        a,
        compare=b,
        labels=("no attention", "attention 1-2"),
        votes_path=tmp_path / "votes.csv",
        work_dir=tmp_path / "work",
    )
    url = launch(demo, host="127.0.0.1", port=free_port(), block=False)
    shot = os.environ.get("AONET_SCREENSHOT", str(tmp_path / "demo.png"))
    try:
        proc = subprocess.run(
            ["node", str(script), url, os.environ.get("AONET_DEMO_IMAGE", str(tmp_path / "photo.png")), shot],
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        demo.close()
    if "Cannot find module" in proc.stderr:
        pytest.skip("npm package playwright-core not found (set PLAYWRIGHT_CORE)")
    assert proc.returncode == 0, proc.stderr[-3000:]
    page = json.loads(proc.stdout.strip().splitlines()[-1])
    assert page["canvases"] >= 2 and "no attention" in page["text"] and "faces" in page["text"]
    assert os.path.getsize(shot) > 10_000


def _bytes_and_files(*folders: Path) -> tuple[int, list[Path]]:
    files = [p for folder in folders if folder.exists() for p in folder.rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files), files


def _rss_bytes() -> int | None:
    """Resident set size of this process (Linux), or None."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


@pytest.mark.parametrize(
    "waves, keep, keep_seconds",
    [
        pytest.param(
            (4, 8, 16, 16, 16), 6, 5.0, marks=pytest.mark.slow, id="60-requests"
        ),  # 25-45 s on 2 cores
        pytest.param((4, 4, 4, 4, 4), 2, 1.0, id="20-requests"),
    ],
)
def test_waves_of_requests_keep_disk_and_memory_bounded(
    runs, tmp_path, monkeypatch, waves, keep, keep_seconds
):
    """Requests in concurrent waves (a quarter of them bad uploads) against concurrency 4: each response's files
    leave the work folder at once; Gradio's cache holds the newest `keep` results plus those younger than
    `keep_seconds` (and the uploads), however many came before; memory does not grow with the requests; at
    shutdown the work folder and every cached file are gone."""
    from concurrent.futures import ThreadPoolExecutor

    from gradio_client import Client, handle_file

    from aonet.demo import close_demo

    cache = tmp_path / "gradio-cache"
    monkeypatch.setenv(
        "GRADIO_TEMP_DIR", str(cache)
    )  # Gradio's cache for this app only, so it can be measured
    good = []
    for i, colour in enumerate(((200, 30, 30), (30, 30, 200), (30, 160, 30))):
        good.append(tmp_path / f"photo{i}.png")
        Image.fromarray(photo(colour)).save(good[-1])
    (tmp_path / "bad.png").write_bytes(b"definitely not a png")
    rec = Reconstructor.from_run(runs["plain"], device="cpu", extract=FAST)
    demo = build_demo(
        rec,
        examples=good[:1],
        votes_path=tmp_path / "votes.csv",
        concurrency=4,
        keep_results=keep,
        keep_seconds=keep_seconds,
    )
    work = demo.aonet_work_dir
    assert work.name.startswith("aonet-demo-")  # a folder of its own, deleted at shutdown
    url = launch(demo, host="127.0.0.1", port=free_port(), block=False)
    client = Client(url, verbose=False, download_files=str(tmp_path / "client"))

    def request(i: int) -> bool:
        if i % 4 == 3:
            with pytest.raises(Exception, match=r"bad\.png: not an image"):
                client.predict(handle_file(str(tmp_path / "bad.png")), "auto", api_name="/reconstruct")
            return False
        view, download, *_ = client.predict(handle_file(str(good[i % 3])), "auto", api_name="/reconstruct")
        assert len(trimesh.load(view, force="mesh").faces) > 0 and Path(download).stat().st_size > 0
        return True

    done, disk, counts, rss = [], [], [], []
    try:
        start = 0
        for wave in waves:
            with ThreadPoolExecutor(wave) as pool:
                done += list(pool.map(request, range(start, start + wave)))
            start += wave
            assert not [p for p in work.rglob("*") if p.is_file()], (
                "a response's files stayed in the work folder"
            )
            size, files = _bytes_and_files(cache, work)
            results = [
                p
                for p in files
                if p.suffix in (".glb", ".obj") or p.name.split("-")[-1] in ("framed.png", "attention.png")
            ]
            disk.append(size)
            counts.append(len(results))
            rss.append(_rss_bytes())
    finally:
        close_demo(demo)
    print(f"result files after each wave: {counts}; bytes: {disk}; RSS: {rss}")
    assert len(done) == sum(waves) and sum(done) == 3 * sum(waves) // 4
    assert counts[0] == 3 * 3, counts  # glb + obj + framed image per result
    most_per_wave = 3 * max(waves) // 4
    assert all(n <= 3 * (keep + most_per_wave) for n in counts), (
        counts
    )  # not all results so far: 3 * sum(done)
    if len(waves) == 5 and waves[-1] == waves[-3]:
        # bytes are bounded like the file count (the newest `keep` plus one wave's results, which may all still be
        # younger than keep_seconds on a slow machine), not by the results so far; was `<= 1.25 * disk[-3]`,
        # which held only when the waves ran more than keep_seconds apart
        per_result = disk[0] / (counts[0] / 3)
        assert disk[-1] <= 1.25 * (keep + most_per_wave) * per_result, disk
        assert disk[-1] < 0.8 * (sum(done) * per_result), disk  # all results kept would be sum(done)
    if rss[1] is not None:
        assert rss[-1] - rss[1] < 150e6, rss
    assert not work.exists()
    left = [p for p in cache.rglob("*") if p.is_file()]
    assert not [p for p in left if p.stat().st_size], f"Gradio's cache kept files after shutdown: {left}"
    # Gradio itself leaves one empty temporary file per upload (its multipart parser's, 0 bytes)
    assert len(left) <= sum(waves)
