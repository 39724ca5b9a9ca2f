"""The paper's reported numbers (docs/FORMULATION.md section 9), as data for ``avo report``.

Only what the paper states as a number is here: drop rates per method and budget
(Table "Drop Rates for all Experiments"), planning seconds per action for T.O. and AVO,
and the relative median-angle claims. The paper gives median angle differences only in a
box-plot figure, never as numbers, so there is no absolute median angle to compare with.

Method keys are the names of the method registry (:data:`avo_core.methods.METHODS`), the
names ``avo evaluate --method`` takes.
"""

from __future__ import annotations

from dataclasses import dataclass

# Display names, in the paper's order (AVO first, then the baselines as in its table).
METHOD_LABELS: dict[str, str] = {
    "avo": "AVO",
    "to": "T.O.",
    "diffusion_to": "Diffusion+T.O.",
    "diffusion_to_contact": "Diffusion+T.O.+Contact cost",
    "hybrid": "Hybrid",
    "single_vf": "Single VF",
}

BUDGET_ORDER: tuple[str, ...] = ("high", "low")

# The paper's baselines (what AVO is compared with); Single VF is an ablation of AVO, not one.
BASELINES: tuple[str, ...] = ("to", "diffusion_to", "diffusion_to_contact", "hybrid")


@dataclass(frozen=True)
class PaperResult:
    """One cell group of the paper: a method under a budget in simulation or on hardware.

    drop_rate: fraction of trials (0.04 = 4 %); plan_s_per_action: mean wall-clock planning
    seconds per executed action (GPU workstation, simulator on CPU), ``None`` where not reported.
    """

    method: str
    budget: str | None  # None: the paper does not say (hardware T.O.)
    setting: str  # "simulation" or "hardware"
    trials: int
    drop_rate: float
    plan_s_per_action: float | None = None


RESULTS: tuple[PaperResult, ...] = (
    PaperResult("avo", "high", "simulation", 50, 0.04, 5.07),
    PaperResult("to", "high", "simulation", 50, 0.04, 4.74),
    PaperResult("diffusion_to", "high", "simulation", 50, 0.14),
    PaperResult("diffusion_to_contact", "high", "simulation", 50, 0.32),
    PaperResult("hybrid", "high", "simulation", 50, 0.10),
    PaperResult("single_vf", "high", "simulation", 50, 0.46),
    PaperResult("avo", "low", "simulation", 50, 0.04, 2.53),
    PaperResult("to", "low", "simulation", 50, 0.08, 2.38),
    PaperResult("avo", "high", "hardware", 10, 0.00),
    PaperResult("avo", "low", "hardware", 10, 0.10),
    PaperResult("to", None, "hardware", 10, 0.30),
)


@dataclass(frozen=True)
class AngleClaim:
    """A relative median-angle-difference claim of the paper's discussion, as stated.

    ``reference`` is ``"same_budget_to"`` (T.O. at the claim's budget) or ``"best_high_baseline"``
    (the high-budget baseline of :data:`BASELINES` with the lowest median angle difference).
    """

    method: str
    budget: str
    reference: str
    text: str
    percent: float  # the stated reduction of the median angle difference, %


ANGLE_CLAIMS: tuple[AngleClaim, ...] = (
    AngleClaim(
        "avo",
        "high",
        "best_high_baseline",
        "42.86 % closer to the goal than the next best method, Diffusion+T.O. (high)",
        42.86,
    ),
    AngleClaim(
        "avo", "low", "same_budget_to", "22.58 % lower median angle difference than T.O. (low)", 22.58
    ),
    AngleClaim(
        "avo",
        "low",
        "best_high_baseline",
        "14.29 % lower median angle difference than the best high-budget baseline",
        14.29,
    ),
)


def angle_claim(method: str, budget: str, reference: str) -> AngleClaim | None:
    """The paper's claim for ``method`` under ``budget`` against ``reference``, or ``None``."""
    for c in ANGLE_CLAIMS:
        if (c.method, c.budget, c.reference) == (method, budget, reference):
            return c
    return None


def paper_result(method: str, budget: str, setting: str = "simulation") -> PaperResult | None:
    """The paper's result for ``method`` under ``budget`` in ``setting``, or ``None``."""
    for r in RESULTS:
        if r.method == method and r.budget == budget and r.setting == setting:
            return r
    return None


def method_label(method: str) -> str:
    """The paper's name of a method key (``"to"`` -> ``"T.O."``); unknown keys are shown as given."""
    return METHOD_LABELS.get(method, method)
