"""TP-LSD's losses (the paper, section 3.4): weighted binary cross-entropy for the root and line
maps, smooth L1 for the displacements on the 5x5 windows around the root points only;
total = 50 * root + 1 * disp + 20 * line (all weights configurable). Not in the paper: an optional
direction term (:func:`direction_loss`, weight ``w_direction``, 0 by default)."""

from __future__ import annotations

from typing import Dict

import torch
import torch.nn.functional as F


def weighted_bce(pred: torch.Tensor, target: torch.Tensor, max_weight: float = 100.0) -> torch.Tensor:
    """BCE with the positive term weighted by the negative-to-positive mass ratio of each image
    (capped at ``max_weight``), so the sparse positives are not drowned out."""
    pred = pred.clamp(1e-6, 1 - 1e-6)
    dims = tuple(range(1, target.dim()))
    pos = target.sum(dims, keepdim=True)
    neg = (1 - target).sum(dims, keepdim=True)
    w = (neg / pos.clamp(min=1.0)).clamp(1.0, max_weight)
    loss = -(w * target * torch.log(pred) + (1 - target) * torch.log(1 - pred))
    return loss.mean()


def displacement_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Smooth L1 over the masked pixels (``mask`` ``(B, 1, H, W)`` or ``(B, H, W)``)."""
    if mask.dim() == 3:
        mask = mask[:, None]
    l = F.smooth_l1_loss(pred, target, reduction="none") * mask
    return l.sum() / (mask.sum() * pred.shape[1]).clamp(min=1.0)


def direction_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The mean over the masked pixels (weighted by ``mask``) of ``|sin|`` of the angle between the
    predicted and the target segment (``end - start`` of the displacements ``(B, 4, H, W)``).

    Why: the displacement loss counts an endpoint's error in pixels whatever the segment's length,
    but a line's angle, which LAP's match tests (under 10 degrees), turns by that error over the
    length: on a short segment the same error turns it several times more. The sine does not
    depend on the predicted length or on which end is which. Lengths under 1e-3 map pixels count
    as 1e-3, which keeps the gradient finite."""
    if mask.dim() == 3:
        mask = mask[:, None]
    vp, vt = pred[:, 2:4] - pred[:, 0:2], target[:, 2:4] - target[:, 0:2]
    cross = vp[:, 0:1] * vt[:, 1:2] - vp[:, 1:2] * vt[:, 0:1]
    norms = vp.norm(dim=1, keepdim=True).clamp(min=1e-3) * vt.norm(dim=1, keepdim=True).clamp(min=1e-3)
    return (cross.abs() / norms * mask).sum() / mask.sum().clamp(min=1.0)


def tplsd_loss(out: Dict[str, torch.Tensor], targets: Dict[str, torch.Tensor], w_root: float = 50.0,
               w_disp: float = 1.0, w_line: float = 20.0, w_direction: float = 0.0) -> Dict[str, torch.Tensor]:
    """The total loss and its parts. ``targets`` holds ``root``, ``disp``, ``disp_mask`` and
    ``line`` batched as :func:`tplsd.encode` makes them (``(B, H, W)`` maps, ``(B, 4, H, W)``).
    With ``w_direction > 0`` the parts include ``direction`` (:func:`direction_loss`)."""
    root_t, line_t = targets["root"][:, None], targets["line"][:, None]
    parts = {
        "root": weighted_bce(out["root"], root_t),
        "disp": displacement_loss(out["disp"], targets["disp"], targets["disp_mask"]),
        "line": weighted_bce(out["line"], line_t),
    }
    parts["total"] = w_root * parts["root"] + w_disp * parts["disp"] + w_line * parts["line"]
    if w_direction > 0:
        parts["direction"] = direction_loss(out["disp"], targets["disp"], targets["disp_mask"])
        parts["total"] = parts["total"] + w_direction * parts["direction"]
    return parts


def distill_loss(out: Dict[str, torch.Tensor], teacher: Dict[str, torch.Tensor], min_score: float = 0.1,
                 w_root: float = 50.0, w_disp: float = 1.0, w_line: float = 0.0) -> Dict[str, torch.Tensor]:
    """Map-for-map distillation from a teacher with the same tri-point maps (:class:`MlsdTiny`):
    the root map against the teacher's as a soft target (the weighted BCE of the labels), the
    displacements by smooth L1 wherever the teacher's root map, max-pooled 3x3, reaches
    ``min_score`` (where it places a segment's midpoint, its displacements mean something), and,
    with ``w_line > 0``, the line map against the teacher's by plain BCE, whose minimum is the
    teacher's map (a teacher with a line map: a TP-LSD file, :class:`OnnxTeacher`). Images the
    teacher does not teach (``data.mix``'s ``distill = false``) are left out before:
    ``trainer.distill_batch``."""
    t_root = teacher["root"].float()
    mask = (F.max_pool2d(t_root, 3, 1, 1) >= min_score).float()
    parts = {"distill_root": weighted_bce(out["root"], t_root),
             "distill_disp": displacement_loss(out["disp"], teacher["disp"].float(), mask)}
    parts["distill"] = w_root * parts["distill_root"] + w_disp * parts["distill_disp"]
    if w_line > 0:
        if "line" not in teacher:
            raise ValueError("distill.line > 0 needs a teacher with a line map (a TP-LSD .onnx file); "
                             "this teacher gives root and displacement maps only")
        # Plain BCE: against a soft target its minimum is the teacher's value, where the labels' weighted
        # BCE would pull each value above it (measured: a line map further from the teacher's than before).
        parts["distill_line"] = F.binary_cross_entropy(out["line"].clamp(1e-6, 1 - 1e-6), teacher["line"].float())
        parts["distill"] = parts["distill"] + w_line * parts["distill_line"]
    return parts
