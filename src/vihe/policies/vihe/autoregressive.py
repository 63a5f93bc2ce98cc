"""RVT-2's autoregressive rotation head (``action.rotation_head=autoregressive``): the x Euler class
first, then y given the x class, then z given the x and y classes; and the jittered ground-truth
classes training conditions on.

The head's trunk is :class:`~vihe.policies.vihe.heads.ActionHead`'s MLP up to its last hidden
layer: its last layer gives the x logits (with the open and collision logits) from the hidden
features ``h``, and :class:`AutoregressiveRotation` gives y and z from ``h`` and one-hot classes.
Acting conditions on the argmax of the axes before (so the decoded classes are the argmax of each
axis in order); training on the ground truth's classes, jittered (:func:`jittered_classes`) so
that the head also answers well when the acting-time class is a few classes off.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

Tensor = torch.Tensor


class AutoregressiveRotation(nn.Module):
    """y and z rotation logits given the classes of the axes before them.

    y reads ``[h, one_hot(x)]``, z reads ``[h, one_hot(x), one_hot(y)]``, each through one hidden
    layer of the trunk's width (as RVT-2's per-axis MLPs): a single linear layer could only add a
    per-class bias to the later axis's logits, the same in every scene, while the hidden layer lets
    the class change how the axis reads the features.
    """

    def __init__(self, hidden: int, n_bins: int) -> None:
        super().__init__()
        self.n_bins = n_bins
        self.y = nn.Sequential(nn.Linear(hidden + n_bins, hidden), nn.GELU(), nn.Linear(hidden, n_bins))
        self.z = nn.Sequential(nn.Linear(hidden + 2 * n_bins, hidden), nn.GELU(), nn.Linear(hidden, n_bins))

    def forward(self, h: Tensor, x_logits: Tensor, condition: Tensor | None = None) -> Tensor:
        """``h (B, hidden)`` the trunk's features, ``x_logits (B, n_bins)``; ``condition (B, 2)``
        int64 the x and y classes to condition on (training), or None: the argmax of x, then of y
        given it (acting). ``-> (B, 3, n_bins)`` float32 logits of x, y given x, z given x and y."""
        nb = self.n_bins
        x_logits = x_logits.float()
        x_class = x_logits.argmax(-1) if condition is None else condition[:, 0]
        one_x = F.one_hot(x_class, nb).to(h.dtype)
        y_logits = self.y(torch.cat((h, one_x), -1)).float()
        y_class = y_logits.argmax(-1) if condition is None else condition[:, 1]
        one_y = F.one_hot(y_class, nb).to(h.dtype)
        z_logits = self.z(torch.cat((h, one_x, one_y), -1)).float()
        return torch.stack((x_logits, y_logits, z_logits), 1)


def shift_classes(classes: Tensor, shifts: Tensor, n_bins: int, wrap: bool) -> Tensor:
    """``classes + shifts``, round the circle (``wrap``: a 360-degree span, class ``n_bins - 1``
    neighbours class 0) or held at the edge classes (a narrower span). Both int64, same shape."""
    shifted = classes + shifts
    return shifted.remainder(n_bins) if wrap else shifted.clamp(0, n_bins - 1)


def jittered_classes(
    classes: Tensor, jitter: int, n_bins: int, wrap: bool, generator: torch.Generator | None
) -> Tensor:
    """``classes`` (int64, any shape) each shifted by a whole number drawn uniformly from
    ``[-jitter, jitter]`` with ``generator`` (on its device; the training step's generator, so a
    resumed run draws the same), then :func:`shift_classes`. ``jitter=0`` draws nothing."""
    if jitter == 0:
        return classes
    device = generator.device if generator is not None else torch.device("cpu")
    shifts = torch.randint(-jitter, jitter + 1, tuple(classes.shape), generator=generator, device=device)
    return shift_classes(classes, shifts.to(classes.device), n_bins, wrap)
