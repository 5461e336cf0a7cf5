"""The category router the paper proposes for its per-category ensemble: an image classifier over categories.

A `Router` is a ResNet (`aonet.models.ResNetEncoder` with c_dim = number of categories, so the ImageNet
normalisation is inside) whose output is class logits. `train_router` either trains one from scratch or starts
from a trained reconstruction run's encoder and, by default, trains only the final linear layer on it ("a small
head on a trained encoder"). It reports per-category top-1 accuracy on the test split (view 000). Saved as
`router.safetensors` + `router.json` (never pickled).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from aonet.errors import AonetError
from aonet.models.encoder import ResNetEncoder

log = logging.getLogger(__name__)

WEIGHTS_FILE = "router.safetensors"
CONFIG_FILE = "router.json"
FORMAT = "aonet-router-v1"
MAX_THREADS = 8
"""Cap on the torch CPU threads `train_router` uses while it runs (`aonet.threads.capped`; an explicit
`--threads` / `aonet.threads.set_threads` count stays as set)."""


@dataclass
class RouterConfig:
    """Architecture and labels of a router (stored as router.json)."""

    categories: list[str]
    """Synset ids, in logit order."""
    category_names: dict[str, str] = field(default_factory=dict)
    img_size: int = 224
    width: int = 64
    """ResNet layer1 channels (64 = ResNet-18)."""
    blocks: tuple[int, int, int, int] = (2, 2, 2, 2)
    attention_layers: tuple[int, ...] = ()
    attention_form: str = "sagan"
    attention_reduction: int = 8
    init_run: str | None = None
    """The reconstruction run whose encoder initialised the backbone, if any."""


class Router(nn.Module):
    """Image classifier over categories: images (B, 3, S, S) in [0, 1] -> logits (B, K)."""

    def __init__(self, config: RouterConfig):
        super().__init__()
        if len(config.categories) < 2:
            raise AonetError(f"a router needs at least 2 categories, got {config.categories}")
        self.config = config
        self.net = ResNetEncoder(
            c_dim=len(config.categories),
            attention_layers=config.attention_layers,
            attention_form=config.attention_form,
            attention_reduction=config.attention_reduction,  # type: ignore[arg-type]
            width=config.width,
            blocks=config.blocks,
        )

    @property
    def categories(self) -> list[str]:
        return self.config.categories

    @property
    def category_names(self) -> dict[str, str]:
        return self.config.category_names

    @property
    def img_size(self) -> int:
        return self.config.img_size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, S, S) float in [0, 1] -> class logits (B, K)."""
        return self.net(images)

    @torch.inference_mode()
    def predict(self, images: torch.Tensor) -> torch.Tensor:
        """Class probabilities (B, K), softmax of the logits (eval mode)."""
        return torch.softmax(self.forward(images).float(), dim=-1)


# --------------------------------------------------------------------------------------------- save / load


def save_router(router: Router, out_dir: str | os.PathLike, metrics: dict[str, Any] | None = None) -> Path:
    """Write out_dir/router.safetensors and out_dir/router.json (config + optional metrics) atomically."""
    from safetensors.torch import save as st_save

    from aonet.fileio import atomic_write_bytes, atomic_write_json

    out_dir = Path(out_dir)
    cfg = json.loads(json.dumps(asdict(router.config)))
    state = {k: v.detach().cpu().contiguous() for k, v in router.state_dict().items()}
    atomic_write_bytes(
        out_dir / WEIGHTS_FILE, st_save(state, metadata={"format": FORMAT, "config": json.dumps(cfg)})
    )
    atomic_write_json(out_dir / CONFIG_FILE, {"format": FORMAT, "config": cfg, "metrics": metrics or {}})
    return out_dir


def load_router(path: str | os.PathLike, device: str | torch.device | None = None) -> Router:
    """Load a router folder written by `save_router` (eval mode).

    Raises:
        FileNotFoundError: no such folder / files. AonetError: a malformed config or weights.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    cfg_file, weights = path / CONFIG_FILE, path / WEIGHTS_FILE
    for f in (cfg_file, weights):
        if not f.is_file():
            raise FileNotFoundError(f"{f}: no such router file (train one with `aonet train-router`)")
    try:
        data = json.loads(cfg_file.read_text())
        raw = data["config"]
        raw["blocks"] = tuple(raw["blocks"])
        raw["attention_layers"] = tuple(raw.get("attention_layers", ()))
        config = RouterConfig(**raw)
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise AonetError(f"{cfg_file}: not a valid router config ({exc})") from None
    router = Router(config)
    try:
        router.load_state_dict(load_file(weights), strict=True)
    except (SafetensorError, RuntimeError) as exc:
        raise AonetError(f"{weights}: weights do not match {cfg_file.name} ({exc})") from None
    router.eval()
    return router.to(device) if device is not None else router


# --------------------------------------------------------------------------------------------- training


def router_from_run(run_dir: str | os.PathLike, categories: list[str], names: dict[str, str]) -> Router:
    """A router whose backbone (and attention blocks) are copied from a reconstruction run's encoder."""
    from aonet.checkpoint import load_model, read_config

    cfg = read_config(run_dir)
    m = cfg.model
    router = Router(
        RouterConfig(
            categories=categories,
            category_names=names,
            img_size=cfg.data.img_size,
            width=m.encoder_width,
            blocks=tuple(m.encoder_blocks),
            attention_layers=tuple(m.attention_layers),
            attention_form=m.attention_form,
            attention_reduction=m.attention_reduction,
            init_run=str(run_dir),
        )
    )
    encoder = load_model(run_dir).encoder
    state = {k: v for k, v in encoder.state_dict().items() if not k.startswith("fc.")}
    missing, unexpected = router.net.load_state_dict(state, strict=False)
    assert not unexpected and set(missing) == {"fc.weight", "fc.bias"}, (missing, unexpected)
    return router


@dataclass
class RouterReport:
    """Test accuracy of a trained router."""

    accuracy: float
    """Top-1 over all test images."""
    per_category: dict[str, float]
    """Top-1 per category name."""
    mean_category_accuracy: float
    counts: dict[str, int]
    confusion: list[list[int]]
    """confusion[true][predicted] over `categories` order."""
    steps: int
    seconds: float

    def table(self) -> str:
        width = max(len(n) for n in self.per_category) if self.per_category else 8
        lines = [f"{'category':<{width}}  {'n':>5}  {'top-1':>6}"]
        for name, acc in self.per_category.items():
            lines.append(f"{name:<{width}}  {self.counts[name]:>5}  {acc:>6.3f}")
        lines.append(
            f"{'mean (classes)':<{width}}  {sum(self.counts.values()):>5}  {self.mean_category_accuracy:>6.3f}"
        )
        lines.append(f"{'all images':<{width}}  {sum(self.counts.values()):>5}  {self.accuracy:>6.3f}")
        return "\n".join(lines)


@torch.inference_mode()
def evaluate_router(
    router: Router, loader: Any, device: torch.device
) -> tuple[float, dict, dict, list[list[int]]]:
    """(accuracy, per-category accuracy by name, counts by name, confusion) over a loader of dataset items."""
    router.eval()
    k = len(router.categories)
    confusion = [[0] * k for _ in range(k)]
    for batch in loader:
        pred = router(batch["image"].to(device)).argmax(dim=-1).cpu()
        for t, p in zip(batch["category_index"].tolist(), pred.tolist(), strict=True):
            confusion[t][p] += 1
    names = [router.category_names.get(s, s) for s in router.categories]
    counts = {names[i]: sum(confusion[i]) for i in range(k)}
    per_cat = {names[i]: confusion[i][i] / counts[names[i]] for i in range(k) if counts[names[i]]}
    total = sum(counts.values())
    accuracy = sum(confusion[i][i] for i in range(k)) / total if total else 0.0
    return accuracy, per_cat, counts, confusion


def train_router(
    data_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    categories: list[str] | None = None,
    init_run: str | os.PathLike | None = None,
    freeze: bool | None = None,
    width: int = 16,
    blocks: tuple[int, int, int, int] = (1, 1, 1, 1),
    img_size: int = 64,
    steps: int = 500,
    batch_size: int = 32,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    device: str | torch.device | None = None,
    seed: int = 0,
    workers: int = 0,
    progress: bool = True,
) -> RouterReport:
    """Train a category router on a dataset in ONet's layout and report test accuracy per category.

    Args:
        data_root: dataset root (metadata.yaml, <synset>/{train,test}.lst, ...).
        out_dir: router folder to write.
        categories: names or synsets to route between (default: all in the dataset).
        init_run: start from this reconstruction run's encoder (its architecture and input size are used;
            width/blocks/img_size are then ignored).
        freeze: train only the final linear layer (default: True with init_run, False from scratch).
        width, blocks, img_size: architecture of a from-scratch router (the defaults are a small ResNet for
            CPUs; width=64, blocks=(2,2,2,2), img_size=224 is ResNet-18 at ONet's input size).
        steps, batch_size, lr, weight_decay: Adam on cross-entropy; training images are random views.
        device: see `aonet.device.select_device`.

    Returns:
        RouterReport on the test split (also stored in router.json under "metrics").
    """
    from torch.utils.data import DataLoader

    from aonet import threads
    from aonet.data import ShapeNetDataset
    from aonet.device import select_device

    dev = select_device(device)
    torch.manual_seed(seed)
    probe = ShapeNetDataset(data_root, "train", categories, img_size=img_size, n_points=1, seed=seed)
    cats, names = list(probe.categories), dict(probe.category_names)
    if init_run is not None:
        router = router_from_run(init_run, cats, names)
        freeze = True if freeze is None else freeze
    else:
        router = Router(
            RouterConfig(
                categories=cats, category_names=names, img_size=img_size, width=width, blocks=tuple(blocks)
            )
        )
        freeze = bool(freeze)
    size = router.img_size
    train_ds = ShapeNetDataset(
        data_root, "train", cats, img_size=size, n_points=1, seed=seed, random_view=True
    )
    test_ds = ShapeNetDataset(
        data_root, "test", cats, img_size=size, n_points=1, seed=seed, random_view=False
    )
    if len(test_ds) == 0:
        raise AonetError(f"{data_root}: the test split of {', '.join(cats)} is empty")
    router.to(dev)
    t_start = time.perf_counter()
    with threads.capped(MAX_THREADS):
        loader = DataLoader(
            train_ds,
            batch_size=min(batch_size, len(train_ds)),
            shuffle=True,
            drop_last=True,
            num_workers=workers,
            generator=torch.Generator().manual_seed(seed),
        )
        step = _fit(
            router,
            loader,
            dev,
            freeze=freeze,
            steps=steps,
            lr=lr,
            weight_decay=weight_decay,
            progress=progress,
        )
        test_loader = DataLoader(test_ds, batch_size=batch_size, shuffle=False, num_workers=workers)
        accuracy, per_cat, counts, confusion = evaluate_router(router, test_loader, dev)
    report = RouterReport(
        accuracy=accuracy,
        per_category=per_cat,
        mean_category_accuracy=sum(per_cat.values()) / len(per_cat) if per_cat else 0.0,
        counts=counts,
        confusion=confusion,
        steps=step,
        seconds=time.perf_counter() - t_start,
    )
    save_router(router.cpu(), out_dir, metrics={"test": asdict(report), "freeze": freeze, "seed": seed})
    return report


def _fit(
    router: Router,
    loader: Any,
    device: torch.device,
    *,
    freeze: bool,
    steps: int,
    lr: float,
    weight_decay: float,
    progress: bool,
) -> int:
    """Adam on cross-entropy for `steps` steps over `loader` (reshuffled each epoch); only the final linear layer
    with `freeze` (BatchNorm statistics frozen too). Returns the steps taken."""
    from tqdm import tqdm

    params = list(router.net.fc.parameters()) if freeze else list(router.parameters())
    for p in router.parameters():
        p.requires_grad_(not freeze)
    for p in params:
        p.requires_grad_(True)
    optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    step, epoch = 0, 0
    bar = tqdm(total=steps, desc="router", disable=not progress, unit="step")
    while step < steps:
        loader.dataset.set_epoch(epoch)
        for batch in loader:
            router.train()
            if freeze:
                router.net.eval()  # frozen BatchNorm statistics too
            logits = router(batch["image"].to(device))
            loss = nn.functional.cross_entropy(logits, batch["category_index"].to(device))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
            if step >= steps:
                break
        epoch += 1
    bar.close()
    for p in router.parameters():
        p.requires_grad_(True)
    return step
