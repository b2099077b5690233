"""Fine-tuning that keeps what a model already does well: the teacher's output as part of the target.

Every fine-tune of the shipped deraining model on real footage fixed the real frames and moved its
output on the simulator's rain, where PilotNet judges it, and PilotNet steered 0.03-0.05° worse on
the moved frames. ``derain train --anchor-model FILE --anchor-share B`` keeps the frozen model at
``FILE`` (normally the one the run starts from, ``--init-from``) as a teacher: on the rainy frames of
the main recording (``--data``, the simulator) the target becomes ``(1 - B) · clear + B · teacher(rainy)``,
so with ``B = 1`` the network is asked to keep its simulator behaviour exactly while the other
recordings (``--extra-data``: rainified real footage) and the clear → clear pairs keep their own
targets. (Li & Hoiem's "learning without forgetting", with the frozen parent's outputs as the
old task's labels.) For the MSE this is exactly ``(1 - B) · MSE(y, clear) + B · MSE(y, teacher)``
up to a constant, so the loss keeps its scale and the learning rate its meaning.

Where the network cannot match the teacher's pixels (a guided output fine-tuned under a plain
teacher), ``--anchor-steering-weight W`` adds W times the frozen PilotNet's disagreement between the
output and the teacher's output (:class:`derain.steering_loss.SteeringFeatureLoss`) on the same
anchored frames only: PilotNet is to read the simulator's derained frames as it read the teacher's,
while the real frames are left to the pixel loss alone.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn


class AnchorError(ValueError):
    """The anchor model cannot be used (and the message names the file and the reason)."""


def anchored_items(dataset: Any) -> torch.Tensor:
    """A bool per training item: True for the main recording's rainy frames (source 0, not a
    clear → clear pair), the items whose target the teacher joins."""
    refs = getattr(dataset, "source", dataset).refs  # CachedPairs wraps the PairedFrames
    return torch.tensor([ref.source == 0 and ref.weather != "clear" for ref in refs], dtype=torch.bool)


def load_teacher(path: str | Path, arch: dict[str, Any] | None) -> nn.Module:
    """The deraining model at ``path`` (exported ONNX or run folder), frozen in eval mode; refused
    unless it is a ``derain_net`` that reads what the run's network reads (the same frames)."""
    from derain.interpolate import InterpolateError, load_any
    from derain.models.from_onnx import OnnxWeightsError

    path = Path(path)
    try:
        model, provenance, _ = load_any(path)
    except (InterpolateError, OnnxWeightsError, FileNotFoundError) as exc:
        raise AnchorError(f"--anchor-model {path}: {exc}") from exc
    if provenance.get("model") != "derain_net":
        raise AnchorError(f"--anchor-model {path}: is a {provenance.get('model')!r} model, not derain_net")
    frames = int((provenance.get("arch") or {}).get("frames", 1))
    wanted = int((arch or {}).get("frames", 1))
    if frames != wanted:
        raise AnchorError(f"--anchor-model {path}: reads {frames} frames, this run's network {wanted}")
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    return model.eval()


class AnchoredLoss:
    """``loss(batch, x, y, target)``: the pixel loss against the target with the teacher's share on
    the anchored items (:func:`anchored_items`), the other items' targets untouched; with a
    ``steering`` loss, plus ``steering_weight`` times the frozen PilotNet's disagreement between the
    output and the teacher's output on the anchored items alone (what keeps PilotNet reading the
    simulator's derained frames as it read the teacher's, where the network cannot match the
    teacher's pixels: a guided output under a plain teacher)."""

    def __init__(
        self,
        teacher: nn.Module,
        anchored: torch.Tensor,
        share: float,
        pixel_loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        steering: nn.Module | None = None,
        steering_weight: float = 0.0,
    ) -> None:
        if not 0.0 < share <= 1.0:
            raise AnchorError(f"--anchor-share must be in (0, 1], got {share}")
        self.teacher = teacher
        self.anchored = anchored
        self.share = float(share)
        self.pixel_loss = pixel_loss
        self.steering = steering
        self.steering_weight = float(steering_weight)

    @torch.no_grad()
    def taught(self, batch: dict[str, Any], x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The batch's anchored rows (a bool per row) and the teacher's output on them (None when
        the batch has none: the real footage's and the clear pairs' batches cost no teacher pass).
        The teacher and the steering loss live on the training device (``train.anchored_loss``)."""
        mask = self.anchored[batch["index"].cpu()].to(x.device)
        if not bool(mask.any()):
            return mask, None
        return mask, self.teacher(x[mask].float()).clamp(0.0, 1.0)

    def __call__(
        self, batch: dict[str, Any], x: torch.Tensor, y: torch.Tensor, target: torch.Tensor
    ) -> torch.Tensor:
        mask, taught = self.taught(batch, x)
        if taught is None:
            return self.pixel_loss(y, target)
        target = target.clone()
        target[mask] = torch.lerp(target[mask], taught.to(target.dtype), self.share)
        loss = self.pixel_loss(y, target)
        if self.steering is not None:
            loss = loss + self.steering_weight * self.steering(y[mask], taught)
        return loss
