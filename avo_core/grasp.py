"""Pressing a grasp by force: joint offsets that make the impedance push with a set normal force.

With joint impedance K_p, holding the target q + dq against a contact that stops the finger
gives a fingertip force f with J^T f = K_p dq. To press with force F along the inward normal
(-n) of each contact the offsets are dq = J^T (-F n) / K_p (docs/SIMULATION.md section 3).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from avo_core.objects.screwdriver import Screwdriver
from avo_core.robots.allegro import FINGERS, HandModel


def press_offsets(
    cfg: Mapping[str, Any],
    q: Tensor,
    euler: Tensor,
    fingers: Sequence[str],
    force: float | Sequence[float],
) -> Tensor:
    """Joint offsets (B, 16) pressing ``fingers`` onto the screwdriver with ``force`` newtons each.

    q: (B, 16) joint positions at contact; euler: (B, 3) object pose. ``force`` is one number
    or one per finger. Fingers not listed get zero offsets.
    """
    if q.ndim != 2 or q.shape[-1] != 16:
        raise ValueError(f"q must have shape (B, 16), got {tuple(q.shape)}")
    if euler.shape != (q.shape[0], 3):
        raise ValueError(f"euler must have shape ({q.shape[0]}, 3), got {tuple(euler.shape)}")
    unknown = [f for f in fingers if f not in FINGERS]
    if unknown:
        raise ValueError(f"unknown finger(s) {unknown}; fingers are {list(FINGERS)}")
    forces = [float(force)] * len(fingers) if isinstance(force, (int, float)) else [float(f) for f in force]
    if len(forces) != len(fingers):
        raise ValueError(f"got {len(forces)} forces for {len(fingers)} fingers")
    hand = HandModel(cfg, device=q.device, dtype=q.dtype)
    obj = Screwdriver(cfg, device=q.device, dtype=q.dtype)
    pos, jac = hand.fingertip_jacobians(q)  # (B, 4, 3), (B, 4, 3, 16)
    kp = float(cfg["scene"]["hand"]["kp"])
    dq = torch.zeros_like(q)
    for f, mag in zip(fingers, forces, strict=True):
        i = FINGERS.index(f)
        contact = obj.sphere_contact_world(pos[:, i], euler, hand.tip_radius)
        push = -mag * contact.normal  # (B, 3) force of the finger on the object
        dq = dq + torch.einsum("bjk,bj->bk", jac[:, i], push) / kp
    return dq
