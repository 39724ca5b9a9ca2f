"""The screwdriver as the planner sees it: a union of capped cylinders pivoting about its tip.

Object frame: origin at the pivot (shaft tip), z along the screwdriver axis. Bottom to top
(``cfg["scene"]["screwdriver"]``): shaft [0, Ls] radius rs, handle [Ls, Ls + Lh] radius rh,
cap [Ls + Lh - tc, Ls + Lh] radius rc (its top face is the top of the screwdriver, as in
``screwdriver.urdf``). The cap turns freely about z, which leaves its geometry unchanged.
Pose: XYZ Euler angles e = (phi, theta, psi), p_world = pivot + R(e) p_obj (see ``rotations``).

Everything is closed form and batched over leading dimensions, float32 or float64:
each part has the exact capped-cylinder signed distance (negative inside); the union takes
the minimum, which is exact outside the object and continuous everywhere, including the
handle/cap rim. For a fingertip sphere (centre p, radius r) the contact quantities are

    dist = sdf(p) - r,   normal n = grad sdf(p),   point c = p - sdf(p) n  (on the surface),

with d dist/dp = n, d n/dp and d c/dp = I - n n^T - sdf d n/dp in closed form. They are
smooth except where two parts tie or the closest feature changes (face -> rim), where the
one-sided derivatives of the part chosen are returned.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from avo_core.objects.rotations import euler_to_matrix_and_jacobian

PARTS: tuple[str, ...] = ("shaft", "handle", "cap")

# Below this radial distance (m) the radial direction is undefined; it is then taken as +x.
# Only points on the axis inside a part, or exactly above/below its flat face, get there,
# and for the latter the radial direction does not enter the result.
_AXIS_EPS = 1e-12


@dataclass
class SphereContact:
    """Signed distance of a sphere to the screwdriver and its derivatives.

    dist:       (...)        surface distance minus the sphere radius (negative: penetration)
    point:      (..., 3)     closest point on the object surface
    normal:     (..., 3)     outward unit surface normal at ``point`` (= d dist / d p)
    dnormal_dp: (..., 3, 3)  [..., i, j] = d normal_i / d p_j
    dpoint_dp:  (..., 3, 3)  [..., i, j] = d point_i / d p_j
    part:       (...)        index into PARTS of the closest part (int64); "cap" on the top face
    ddist_de, dnormal_de, dpoint_de: (..., 3), (..., 3, 3), (..., 3, 3) derivatives w.r.t. the
        Euler angles (phi, theta, psi), last index; set by the world-frame query only.
    All vectors are in the frame the query was made in.
    """

    dist: Tensor
    point: Tensor
    normal: Tensor
    dnormal_dp: Tensor
    dpoint_dp: Tensor
    part: Tensor
    ddist_de: Tensor | None = None
    dnormal_de: Tensor | None = None
    dpoint_de: Tensor | None = None

    @property
    def ddist_dp(self) -> Tensor:
        """(..., 3) d dist / d p: the normal."""
        return self.normal


def _check_points(p: Any, dtype: torch.dtype, device: torch.device, what: str = "p") -> Tensor:
    if not isinstance(p, Tensor):
        raise ValueError(f"{what} must be a torch.Tensor of shape (..., 3), got {type(p).__name__}")
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"{what} must have shape (..., 3), got {tuple(p.shape)}")
    if p.dtype != dtype or p.device != device:
        raise ValueError(
            f"{what} is {p.dtype} on {p.device}; this model is {dtype} on {device}: "
            f"convert with .to(dtype={dtype}, device='{device}')"
        )
    return p


class Screwdriver:
    """Geometry, pose maps and sphere contacts of the screwdriver.

    ``cfg`` is the loaded config or its ``scene`` section. Tensors passed in must have the
    model's dtype and device.
    """

    def __init__(
        self,
        cfg: Mapping[str, Any],
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        scene = cfg["scene"] if "scene" in cfg else cfg
        sd = scene["screwdriver"]
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.device = torch.empty(0, device=device).device  # canonical form: "cuda" -> cuda:0
        self.dtype = dtype
        rs, ls = float(sd["shaft_radius"]), float(sd["shaft_length"])
        rh, lh = float(sd["handle_radius"]), float(sd["handle_length"])
        rc, tc = float(sd["cap_radius"]), float(sd["cap_thickness"])
        for name, v in (("shaft_radius", rs), ("shaft_length", ls), ("handle_radius", rh)):
            if v <= 0.0:
                raise ValueError(f"scene.screwdriver.{name} must be > 0, got {v}")
        for name, v in (("handle_length", lh), ("cap_radius", rc), ("cap_thickness", tc)):
            if v <= 0.0:
                raise ValueError(f"scene.screwdriver.{name} must be > 0, got {v}")
        if tc > lh:
            raise ValueError(f"scene.screwdriver.cap_thickness ({tc}) must not exceed handle_length ({lh})")
        top = ls + lh
        self.length = top
        # Per part (shaft, handle, cap): radius, axial centre, half length; (3,) each.
        self.radius = self._t([rs, rh, rc])
        self.z_mid = self._t([0.5 * ls, ls + 0.5 * lh, top - 0.5 * tc])
        self.half = self._t([0.5 * ls, 0.5 * lh, 0.5 * tc])
        self.cap_center = self._t([0.0, 0.0, top])  # centre of the cap's top face, object frame
        self.pivot = self._t([float(v) for v in sd["pivot_pos"]])  # world
        masses = [float(sd["shaft_mass"]), float(sd["handle_mass"]), float(sd["cap_mass"])]
        self.mass = sum(masses)
        com_z = (
            masses[0] * 0.5 * ls + masses[1] * (ls + 0.5 * lh) + masses[2] * (top - 0.5 * tc)
        ) / self.mass
        self.com = self._t([0.0, 0.0, com_z])  # centre of mass in the object frame
        self.planner_mass = float(sd["planner_mass"])
        tie = 1e-12 if dtype == torch.float64 else 1e-7  # metres: well above rounding, far below geometry
        self._tie_bias = self._t([0.0, tie, 2.0 * tie])

    def _t(self, v: list[float]) -> Tensor:
        return torch.tensor(v, dtype=self.dtype, device=self.device)

    # ----------------------------------------------------------------- object frame

    def sdf(self, p_obj: Tensor) -> Tensor:
        """Signed distance (...) of points (..., 3) in the object frame (negative inside)."""
        return self.sphere_contact(p_obj, 0.0).dist

    def sphere_contact(self, p_obj: Tensor, radius: float) -> SphereContact:
        """Contact of spheres with centres p_obj (..., 3) (object frame) and radius ``radius``."""
        p = _check_points(p_obj, self.dtype, self.device, "p_obj")
        x, y, z = p[..., 0:1], p[..., 1:2], p[..., 2:3]  # (..., 1): broadcast against the 3 parts
        rho = torch.sqrt(x * x + y * y)
        on_axis = rho < _AXIS_EPS
        safe = torch.where(on_axis, torch.ones_like(rho), rho)
        ex = torch.where(on_axis, torch.ones_like(x), x / safe)  # radial unit vector (ex, ey, 0)
        ey = torch.where(on_axis, torch.zeros_like(y), y / safe)
        dz = z - self.z_mid
        sz = torch.where(dz >= 0, torch.ones_like(dz), -torch.ones_like(dz))
        u = rho - self.radius  # (..., 3) radial excess
        v = dz.abs() - self.half  # (..., 3) axial excess
        up, vp = u.clamp(min=0.0), v.clamp(min=0.0)
        outside_len = torch.sqrt(up * up + vp * vp)
        inside = (u <= 0) & (v <= 0)
        d_parts = torch.where(inside, torch.maximum(u, v), outside_len)
        # Nearest part; among parts tied to rounding (the cap's faces coincide with the handle's
        # top and side) the higher one wins, so a fingertip on the top face reports "cap".
        part = (d_parts - self._tie_bias).argmin(dim=-1)  # (...)
        pick = part.unsqueeze(-1)
        dist_sdf = torch.gather(d_parts, -1, pick).squeeze(-1)  # (...)

        def sel(t: Tensor) -> Tensor:
            return torch.gather(t.expand(*d_parts.shape), -1, pick).squeeze(-1)

        u_s, v_s, sz_s, d_s = sel(u), sel(v), sel(sz), dist_sdf
        ex_s, ey_s, rho_s = ex[..., 0], ey[..., 0], rho[..., 0]
        radius_s = self.radius[part]
        # Which feature: radial face, flat face, or rim (outside both).
        rim = (u_s > 0) & (v_s > 0)
        radial = ((u_s > 0) & (v_s <= 0)) | ((u_s <= 0) & (v_s <= 0) & (u_s > v_s))
        rim_len = torch.where(rim, d_s, torch.ones_like(d_s))
        w_r = torch.where(
            rim, u_s / rim_len, torch.where(radial, torch.ones_like(d_s), torch.zeros_like(d_s))
        )
        w_z = torch.where(
            rim, v_s / rim_len, torch.where(radial, torch.zeros_like(d_s), torch.ones_like(d_s))
        )
        zero = torch.zeros_like(d_s)
        e_r = torch.stack([ex_s, ey_s, zero], dim=-1)  # (..., 3)
        e_z = torch.stack([zero, zero, sz_s], dim=-1)
        n = w_r[..., None] * e_r + w_z[..., None] * e_z

        # d e_r / d p = (P_xy - e_r e_r^T) / rho (zero on the axis, where it is not used).
        eye = torch.eye(3, dtype=self.dtype, device=self.device)
        p_xy = torch.diag(torch.tensor([1.0, 1.0, 0.0], dtype=self.dtype, device=self.device))
        inv_rho = torch.where(rho_s > _AXIS_EPS, 1.0 / torch.where(rho_s > _AXIS_EPS, rho_s, 1.0), 0.0)
        d_er = (p_xy - e_r[..., :, None] * e_r[..., None, :]) * inv_rho[..., None, None]
        # Rim: n = (p - c_rim) / d with c_rim = R e_r + (z_mid + s h) e_z, d c_rim / dp = R d_er.
        nn = n[..., :, None] * n[..., None, :]
        rim_dn = (eye - nn) @ (eye - radius_s[..., None, None] * d_er) / rim_len[..., None, None]
        face_dn = torch.where(radial[..., None, None], d_er, torch.zeros_like(d_er))
        dn = torch.where(rim[..., None, None], rim_dn, face_dn)

        point = p - d_s[..., None] * n
        dpoint = eye - nn - d_s[..., None, None] * dn
        return SphereContact(
            dist=d_s - radius, point=point, normal=n, dnormal_dp=dn, dpoint_dp=dpoint, part=part
        )

    # ----------------------------------------------------------------- pose

    def rotation(self, euler: Tensor) -> tuple[Tensor, Tensor]:
        """R (..., 3, 3) object-to-world and dR/de (..., 3, 3, 3) (last index: phi, theta, psi)."""
        _check_points(euler, self.dtype, self.device, "euler")
        return euler_to_matrix_and_jacobian(euler)

    def object_to_world(self, p_obj: Tensor, euler: Tensor) -> Tensor:
        """Points (..., 3) in the object frame -> world, object pose euler (..., 3); broadcasts."""
        r, _ = self.rotation(euler)
        return self.pivot + (r @ p_obj[..., None])[..., 0]

    def world_to_object(self, p_world: Tensor, euler: Tensor) -> Tensor:
        """Points (..., 3) in the world -> object frame, object pose euler (..., 3); broadcasts."""
        r, _ = self.rotation(euler)
        return (r.transpose(-1, -2) @ (p_world - self.pivot)[..., None])[..., 0]

    def sphere_contact_world(self, p_world: Tensor, euler: Tensor, radius: float) -> SphereContact:
        """World-frame contact of spheres p_world (..., 3) with the object at pose euler (..., 3).

        Returns world-frame point/normal and derivatives w.r.t. the sphere centre (``*_dp``)
        and the Euler angles (``*_de``, last index phi, theta, psi). Broadcasts p against euler.
        """
        _check_points(p_world, self.dtype, self.device, "p_world")
        r, dr = self.rotation(euler)
        rel = p_world - self.pivot
        shape = torch.broadcast_shapes(rel.shape[:-1], r.shape[:-2])
        rel = rel.expand(*shape, 3)
        r = r.expand(*shape, 3, 3)
        dr = dr.expand(*shape, 3, 3, 3)
        rt = r.transpose(-1, -2)
        p_obj = (rt @ rel[..., None])[..., 0]
        c = self.sphere_contact(p_obj, radius)
        # d p_obj / d e_k = dR_k^T rel: (..., 3 [i], 3 [k]).
        dpobj_de = torch.einsum("...jik,...j->...ik", dr, rel)
        n_w = (r @ c.normal[..., None])[..., 0]
        point_w = self.pivot + (r @ c.point[..., None])[..., 0]
        # dR_k n_obj and dR_k c_obj: (..., 3 [i], 3 [k]).
        dr_n = torch.einsum("...ijk,...j->...ik", dr, c.normal)
        dr_c = torch.einsum("...ijk,...j->...ik", dr, c.point)
        return SphereContact(
            dist=c.dist,
            point=point_w,
            normal=n_w,
            dnormal_dp=r @ c.dnormal_dp @ rt,
            dpoint_dp=r @ c.dpoint_dp @ rt,
            part=c.part,
            ddist_de=(c.normal[..., None, :] @ dpobj_de)[..., 0, :],
            dnormal_de=dr_n + r @ c.dnormal_dp @ dpobj_de,
            dpoint_de=dr_c + r @ c.dpoint_dp @ dpobj_de,
        )
