"""The thread and wait policy (aonet.threads) and the cold-start model path (own ResNet-18, meta-device loading)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from aonet import threads
from aonet.errors import AonetError

REPO = Path(__file__).resolve().parents[1]


def stat_text(busy: int, idle: int) -> str:
    """A /proc/stat with `busy` ticks split over user/system/softirq/steal and `idle` idle ticks."""
    user, system, softirq = busy // 2, busy // 4, busy // 8
    steal = busy - user - system - softirq
    return (
        f"cpu  {user} 0 {system} {idle} 0 0 {softirq} {steal} 0 0\n"
        f"cpu0 1 2 3 4 5 6 7 8 0 0\nintr 1 2\nprocs_running 3\n"
    )


# ---------------------------------------------------------------------------------------- wait policy (env)


def test_environment_bounded_spin_unless_user_or_too_late():
    env: dict[str, str] = {}
    assert threads.configure_environment(env, modules={}) == "bounded spin (GOMP_SPINCOUNT=300000)"
    assert env == {"GOMP_SPINCOUNT": "300000"}
    for name in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME"):  # the user's choice is kept
        env = {name: "PASSIVE"}
        assert threads.configure_environment(env, modules={}) == f"user's {name}=PASSIVE"
        assert env == {name: "PASSIVE"}
    env = {}
    assert threads.configure_environment(env, modules={"torch": object()}).startswith("too late")
    assert env == {}
    env = {"AONET_THREADS": "off"}
    assert threads.configure_environment(env, modules={}) == "off" and "GOMP_SPINCOUNT" not in env


def test_cli_sets_the_policy_before_torch_loads():
    """In fresh processes: GOMP_SPINCOUNT is in the environment at the moment torch is imported (CLI), a user's
    OMP_WAIT_POLICY is left alone, --threads is applied and logged, and the model path never imports torchvision."""
    probe = (
        "import os, sys\n"
        "seen = []\n"
        "class Spy:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch' and not seen: seen.append(os.environ.get('GOMP_SPINCOUNT'))\n"
        "sys.meta_path.insert(0, Spy())\n"
        "from aonet.cli import main\n"
        "rc = main(sys.argv[1:])\n"
        "import torch\n"
        "print('RESULT', seen[0], torch.get_num_threads(), 'torchvision' in sys.modules, rc)\n"
    )
    drop = ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME", "AONET_THREADS")
    base = {k: v for k, v in os.environ.items() if k not in drop}
    base["PYTHONPATH"] = str(REPO)
    out = subprocess.run(
        [sys.executable, "-c", probe, "info", "--preset", "tiny", "--threads", "1"],
        env=base,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "RESULT 300000 1 False 0" in out.stdout, out.stdout + out.stderr
    assert (
        "aonet: fixed by --threads/AONET_THREADS: 1 thread, bounded spin (GOMP_SPINCOUNT=300000)"
        in out.stderr
    )
    out = subprocess.run(
        [sys.executable, "-c", probe, "info", "--preset", "tiny"],
        env={**base, "OMP_WAIT_POLICY": "PASSIVE"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "RESULT None" in out.stdout, out.stdout + out.stderr


def test_the_program_imports_torch_uncollected_after_the_policy_and_freezes_at_the_end():
    """`entry` (the console script, `python -m aonet`): torch is imported before the command, with the wait policy
    already in the environment, the collector enabled again afterwards, a first load reading taken (so that the
    command's first adapt() can decide) and the heap frozen when the command returns; a torch-free command
    (compare) does not import torch; `main` (in-process callers) freezes nothing."""
    probe = (
        "import gc, os, sys\n"
        "seen = []\n"
        "class Spy:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch' and not seen: seen.append((os.environ.get('GOMP_SPINCOUNT'), gc.isenabled()))\n"
        "sys.meta_path.insert(0, Spy())\n"
        "from aonet.cli import entry, main\n"
        "sys.argv = ['aonet'] + sys.argv[1:]\n"
        "rc = main(['compare', 'no-a', 'no-b']) if sys.argv[1] == 'main' else entry()\n"
        "from aonet import threads\n"
        "read = threads._POLICY is not None and threads._POLICY._last is not None\n"
        "print('RESULT', rc, seen, 'torch' in sys.modules, gc.isenabled(), gc.get_freeze_count() > 0, read)\n"
    )
    drop = ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME", "AONET_THREADS")
    env = {k: v for k, v in os.environ.items() if k not in drop} | {"PYTHONPATH": str(REPO)}

    def run(*argv: str) -> str:
        out = subprocess.run(
            [sys.executable, "-c", probe, *argv], env=env, capture_output=True, text=True, timeout=120
        )
        return out.stdout + out.stderr

    out = run("info", "--preset", "tiny")
    assert "RESULT 0 [('300000', False)] True True True True" in out, out
    out = run("compare", "no-a", "no-b")
    assert "RESULT 2 [] False True True False" in out, out
    out = run("main")
    assert "RESULT 2 [] False True False False" in out, out


# ---------------------------------------------------------------------------------------- free cores


def test_free_cores_from_proc_stat():
    b0, _ = threads.parse_cpu_ticks(stat_text(1000, 5000))
    b1, _ = threads.parse_cpu_ticks(stat_text(1150, 5050))
    assert b1 - b0 == 150  # user + system + softirq + steal, not idle
    # 1.5 cores busy for 1 s, 0.5 of them ours: other processes hold 1 core of 2
    assert threads.free_cores(150, 0.5, 1.0, ncpu=2) == pytest.approx(1.0)
    assert threads.free_cores(60, 0.5, 1.0, ncpu=2) == pytest.approx(1.9)
    assert threads.free_cores(500, 0.0, 1.0, ncpu=2) == 0.0  # clamped
    assert threads.free_cores(0, 0.3, 1.0, ncpu=4) == 4.0  # own time above the total (tick rounding): clamped
    assert [threads.threads_for(f, 4) for f in (0.0, 0.4, 0.6, 1.5, 3.9, 9.0)] == [1, 1, 1, 2, 4, 4]
    with pytest.raises(ValueError):
        threads.parse_cpu_ticks("intr 1\n")


class FakeTorch:
    """torch.get_num_threads / set_num_threads stand-ins (a 4-CPU machine on any test host)."""

    def __init__(self, monkeypatch, n: int):
        self.n, self.calls = n, []
        monkeypatch.setattr(torch, "get_num_threads", lambda: self.n)
        monkeypatch.setattr(torch, "set_num_threads", self.set)

    def set(self, n: int) -> None:
        self.calls.append(n)
        self.n = n


def scripted_policy(seq: list[tuple[float, float, int]]) -> threads.ThreadPolicy:
    """A 4-CPU ThreadPolicy whose clock, own CPU time and /proc/stat busy ticks follow `seq` (one entry per sample)."""
    walls, stats, cur = iter(w for w, _, _ in seq), iter(seq), {}

    def read_stat():
        _, cur["cpu"], busy = next(stats)
        return stat_text(busy, 10**6)

    p = threads.ThreadPolicy(
        read_stat=read_stat, clock=lambda: next(walls), cpu_time=lambda: cur["cpu"], hz=100.0
    )
    p.ncpu = p.limit = 4
    return p


def test_niced_work_is_free_cores_only_where_it_yields(monkeypatch, tmp_path):
    """/proc/stat's `nice` ticks (processes with nice > 0) count as idle where they yield to aonet and as load where
    they compete (aonet niced too, or session autogroups on); a sustained niced load of 3 cores of 4 lowers only
    the policy for which it competes."""
    text = "cpu  100 300 50 1000 20 5 5 20 0 0\n"
    assert threads.parse_cpu_ticks(text) == (480, 1500)
    assert threads.parse_cpu_ticks(text, count_nice=False) == (180, 1500)
    fake = FakeTorch(monkeypatch, 4)
    for competes, want in ((False, 4), (True, 1)):
        walls, own, ticks = iter(range(10)), iter(range(10)), iter(range(10))

        def read_stat(ticks=ticks):  # each 1 s interval: 1 core ours (user), 3 cores of niced work
            k = next(ticks)
            return f"cpu  {100 * k} {300 * k} 0 {10**6} 0 0 0 0 0 0\n"

        p = threads.ThreadPolicy(
            read_stat=read_stat, clock=lambda w=walls: next(w), cpu_time=lambda o=own: next(o), hz=100.0,
            nice_competes=lambda c=competes: c,
        )  # fmt: skip
        p.ncpu = p.limit = 4
        fake.n = 4
        for _ in range(4):
            p.adapt(environ={})
        assert fake.n == want, competes

    monkeypatch.setattr(os, "getpriority", lambda *a: 0)
    for text, competes in (("1\n", True), ("0\n", False)):
        flag = tmp_path / f"sched_autogroup_enabled_{text.strip()}"  # one file each: the switch is read once
        flag.write_text(text)
        assert threads.niced_work_competes(flag) is competes
    assert threads.niced_work_competes(tmp_path / "missing") is False  # no autogroups: nice orders all
    monkeypatch.setattr(os, "getpriority", lambda *a: 10)
    assert threads.niced_work_competes(tmp_path / "missing") is True  # aonet niced itself


def test_policy_down_at_once_up_after_two_samples(monkeypatch):
    fake = FakeTorch(monkeypatch, 4)
    seq = [
        (0, 0, 0),  # (wall s, own CPU s, all-CPU busy ticks); each interval is 1 s:
        (1, 1, 400),  # 4 busy, 1 ours -> 3 others -> 1 free -> 1 thread at once
        (2, 2, 500),  # 1 busy, 1 ours -> 4 free -> pending
        (3, 3, 700),  # 2 busy, 1 ours -> 3 free: second higher sample -> raise to min(4, 3) = 3
        (4, 4, 900),  # 3 free: stays
        (5, 5, 1000),  # 4 free: pending only
        (5.1, 5, 1000),
    ]  # 0.1 s later: too soon to sample, nothing changes
    p = scripted_policy(seq)
    assert [p.adapt({}) for _ in seq] == [4, 1, 1, 3, 3, 3, 3]
    assert fake.calls == [1, 3] and p.source == "auto"


def test_an_interval_spent_waiting_does_not_change_the_count(monkeypatch):
    """Others' work while this process waited (e.g. another benchmark worker, a server between requests) is not
    contention with aonet's computation: only intervals in which aonet itself ran decide."""
    fake = FakeTorch(monkeypatch, 4)
    seq = [
        (0, 0, 0),
        (5, 0.1, 2000),  # 5 s: others held all 4 cores, we used 0.1 CPU s (waiting): no decision
        (6, 1.1, 2100),  # 1 s computing, nobody else: 4 free, stays
        (7, 2.1, 2500),  # 1 s computing beside 3 busy cores: 1 free -> 1 thread at once
    ]
    p = scripted_policy(seq)
    assert [p.adapt({}) for _ in seq] == [4, 4, 4, 1]
    assert fake.calls == [1]


def test_explicit_settings_win(monkeypatch):
    busy = iter(
        range(0, 10**6, 400)
    )  # every interval: all 4 CPUs busy, 1 s of it ours, 3 cores with other work
    walls = iter(range(10**6))
    own = iter(range(10**6))

    def policy(n: int, env: dict[str, str]) -> tuple[threads.ThreadPolicy, FakeTorch]:
        fake = FakeTorch(monkeypatch, n)
        p = threads.ThreadPolicy(
            read_stat=lambda: stat_text(next(busy), 0),
            clock=lambda: next(walls),
            cpu_time=lambda: float(next(own)),
            hz=100.0,
        )
        p.ncpu = p.limit = 4
        for _ in range(3):
            p.adapt(env)
        return p, fake

    p, fake = policy(4, {"OMP_NUM_THREADS": "3"})
    assert (p.source, fake.calls) == ("OMP_NUM_THREADS", [])
    p, fake = policy(4, {"AONET_THREADS": "2"})
    assert (p.source, fake.n, fake.calls) == ("--threads/AONET_THREADS", 2, [2])
    p, fake = policy(4, {"AONET_THREADS": "off"})
    assert (p.source, fake.calls) == ("off", [])
    p, fake = policy(3, {})  # torch already set to 3 (not OpenMP's one per CPU) before aonet looked
    assert (p.source, fake.calls) == ("torch.set_num_threads", [])
    p, fake = policy(4, {})  # auto: the load drives it down to 1 ...
    assert (p.source, fake.n) == ("auto", 1)
    torch.set_num_threads(3)  # ... until the user sets a count: theirs wins from then on
    fake.calls.clear()
    assert (
        [p.adapt({}) for _ in range(3)] == [3, 3, 3]
        and fake.calls == []
        and p.source == "torch.set_num_threads"
    )
    p.fix(2, "--threads/AONET_THREADS")
    assert fake.n == 2 and p.adapt({}) == 2


def test_split_cores_caps_auto_only(monkeypatch):
    fake = FakeTorch(monkeypatch, 4)
    p = threads.ThreadPolicy(read_stat=lambda: None)
    p.ncpu = p.limit = 4
    p.adapt({})
    p.cap(2)
    assert fake.n == 2 and p.adapt({}) == 2
    p.fix(3, "--threads/AONET_THREADS")
    p.cap(1)
    assert fake.n == 3


class _Items(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 2

    def __getitem__(self, i: int) -> tuple[int, str]:
        return torch.get_num_threads(), threads.policy().source


def test_dataloader_workers_get_one_thread():
    loader = torch.utils.data.DataLoader(
        _Items(), batch_size=None, num_workers=1, worker_init_fn=threads.worker_init
    )
    assert [tuple(x) for x in loader] == [(1, "dataloader worker")] * 2


def test_per_item_loops_adapt_at_each_item(tiny_data, tmp_path, monkeypatch):
    """generate adapts at its start and per mesh it makes (not per mesh it keeps), validation and retrieval's
    embedding per batch: a long loop follows the load (aonet.threads); one that never adapts keeps its count."""
    import aonet
    from aonet.extract import ExtractOptions
    from aonet.generate import generate
    from aonet.retrieval import ImageEmbedder, embed_shapes
    from aonet.training.validation import validate

    calls = []
    monkeypatch.setattr(threads, "adapt", lambda: calls.append(1) or torch.get_num_threads())
    torch.manual_seed(0)
    model = aonet.build_model("tiny")
    aonet.save_model(model, tmp_path / "run", config=aonet.get_config("tiny"))
    options = ExtractOptions(resolution0=16, upsampling_steps=0, bf16=False)
    made = generate(tmp_path / "run", tiny_data, "test", tmp_path / "gen", device="cpu", progress=False,
                    options=options)  # fmt: skip
    assert made["generated"] == 2 and len(calls) == 1 + 2  # at the start, then per mesh (2 test shapes)
    kept = generate(tmp_path / "run", tiny_data, "test", tmp_path / "gen", device="cpu", progress=False,
                    options=options)  # fmt: skip
    assert kept["skipped_existing"] == 2 and len(calls) == 3 + 1

    batch = {"image": torch.rand(2, 3, 64, 64), "points": torch.rand(2, 64, 3) - 0.5,
             "occupancies": torch.rand(2, 64).round(), "points_iou": torch.rand(2, 64, 3) - 0.5,
             "occupancies_iou": torch.rand(2, 64).round()}  # fmt: skip
    assert validate(model, [batch] * 3)["n"] == 6 and len(calls) == 4 + 3

    embedder = ImageEmbedder(embed=lambda x: x.flatten(1)[:, :8], img_size=16, name="pixels")
    shapes = [("03001627", m) for m in (tiny_data / "03001627" / "train.lst").read_text().split()]
    embeddings, _ = embed_shapes(embedder, tiny_data, shapes, batch_size=3)
    assert len(embeddings) == 4 * len(shapes) and len(calls) == 7 + -(-len(embeddings) // 3)


# ---------------------------------------------------------------------------------------- cold-start model path


def test_resnet18_is_torchvisions():
    """Same keys, shapes, seeded initial weights and outputs as torchvision's resnet18 (fc removed)."""
    tv_models = pytest.importorskip("torchvision.models")
    from aonet.models.encoder import ResNet

    torch.manual_seed(0)
    tv = tv_models.resnet18(weights=None)
    tv.fc = torch.nn.Identity()
    torch.manual_seed(0)
    ours = ResNet()
    a, b = tv.state_dict(), ours.state_dict()
    assert list(a) == list(b)
    assert all(a[k].shape == b[k].shape and torch.equal(a[k], b[k]) for k in a)
    torch.manual_seed(1)
    for t in a.values():  # trained-looking weights and BN statistics
        if t.is_floating_point():
            t.copy_(torch.randn_like(t) * 0.1 + (1.0 if t.ndim == 1 else 0.0))
    ours.load_state_dict(a)
    tv.eval(), ours.eval()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), tv(x), rtol=0, atol=0)


def test_meta_device_load_equals_normal_build(tmp_path):
    import aonet
    from aonet.checkpoint import build_loaded_model

    torch.manual_seed(0)
    model = aonet.build_model("tiny+attn12")
    for name, t in model.state_dict().items():
        if t.is_floating_point() and "running" in name:
            t.copy_(torch.rand_like(t) + 0.5)
    model.eval()
    aonet.save_model(model, tmp_path / "run")
    loaded = aonet.load_model(tmp_path / "run")
    a, b = model.state_dict(), loaded.state_dict()
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert not any(t.is_meta for t in [*loaded.parameters(), *loaded.buffers()])
    assert torch.equal(loaded.encoder.mean, model.encoder.mean) and torch.equal(
        loaded.encoder.std, model.encoder.std
    )
    images, points = torch.rand(2, 3, 64, 64), torch.rand(2, 100, 3) - 0.5
    with torch.no_grad():
        assert torch.equal(loaded(points, images), model(points, images))
    state = dict(a)
    state.pop("decoder.fc_out.bias")
    with pytest.raises(AonetError, match="do not match"):
        build_loaded_model(model.config, state, name="x.safetensors")
