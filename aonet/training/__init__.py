"""Training: `train(cfg, out_dir) -> run_dir`, resumable bit for bit, single process or DDP (`torchrun`).

Loss (Mescheder et al., CVPR 2019; im2mesh `onet/training.py`, `compute_loss`): binary cross-entropy on the
occupancy logits, summed over the T sampled points of a shape and averaged over the batch. Data order and sampling
are a pure function of (seed, step), so a resumed run rebuilds exactly the batches an uninterrupted run would see,
and `train.batch_size` is the *global* batch: under DDP each of W ranks loads 1/W of it, gradients are averaged and
BatchNorm statistics are synchronised over the ranks (`train.sync_bn`).

Modules:
    trainer       `train` and the `Trainer` (setup / train_step / validate / save / run)
    sampling      the step -> batch map (`step_indices`, `StepBatchSampler`) and the item datasets
    validation    validation loss and IoU (`aonet.metrics.iou`), the TensorBoard prediction grid
    schedule      the optional learning-rate schedule (`train.lr_schedule`)
    distributed   torchrun environment, process group, BatchNorm over all ranks
    runlog        the run directory's files: log.jsonl, summary.json, train_config.json, latest checkpoint
    resume        the config a resumed run continues with (`resolve_resume_config`, RUNTIME_FIELDS)
    signals       SIGTERM / SIGUSR1 -> stop after the current step
    divergence    the NaN guard's message (bad data or diverged weights)
    loss          `occupancy_loss`, autocast
"""

from aonet.training.distributed import GlobalBatchNorm, convert_batchnorm
from aonet.training.divergence import TrainingDiverged
from aonet.training.loss import occupancy_loss
from aonet.training.resume import RUNTIME_FIELDS, command_config, resolve_resume_config
from aonet.training.runlog import LATEST, LOG_FILE, SUMMARY_FILE, TRAIN_CONFIG_FILE, read_log
from aonet.training.sampling import StepBatchSampler, step_indices
from aonet.training.schedule import lr_factor
from aonet.training.trainer import Trainer, train
from aonet.training.validation import render_predictions, validate

__all__ = [
    "LATEST",
    "LOG_FILE",
    "RUNTIME_FIELDS",
    "SUMMARY_FILE",
    "TRAIN_CONFIG_FILE",
    "GlobalBatchNorm",
    "StepBatchSampler",
    "Trainer",
    "TrainingDiverged",
    "command_config",
    "convert_batchnorm",
    "lr_factor",
    "occupancy_loss",
    "read_log",
    "render_predictions",
    "resolve_resume_config",
    "step_indices",
    "train",
    "validate",
]
