"""The report that every ``nerfvol.testing`` check returns: each comparison, its worst error."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["CheckError", "Finding", "Recorder", "Report"]


@dataclass(frozen=True)
class Finding:
    """One comparison: ``quantity`` of ``case`` (at ``rule``, ``dtype``) against its reference.

    ``error`` is the largest absolute difference; ``ratio`` that difference over the allowed
    one (``atol + rtol |reference|``; 0 for an exact match, inf for NaN or a mismatch where no
    difference is allowed); ``where`` names the input at the worst element, ``detail`` the
    values there; ``hint`` what usually causes this failure.
    """

    case: str
    rule: str
    dtype: str
    quantity: str
    passed: bool
    error: float = 0.0
    ratio: float = 0.0
    where: str = ""
    detail: str = ""
    hint: str = ""

    def line(self) -> str:
        at = f" at {self.where}" if self.where else ""
        det = f": {self.detail}" if self.detail else ""
        return f"{self.case} [{self.rule}, {self.dtype}] {self.quantity}{at}{det}"


@dataclass
class Report:
    """What a check ran: every :class:`Finding`, the failures, the worst margin."""

    title: str
    findings: list[Finding] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(f.passed for f in self.findings)

    @property
    def failures(self) -> list[Finding]:
        return [f for f in self.findings if not f.passed]

    @property
    def cases(self) -> list[str]:
        return sorted({f.case for f in self.findings})

    @property
    def worst(self) -> Finding | None:
        """The finding closest to (or furthest past) its tolerance."""
        return max(self.findings, key=lambda f: f.ratio, default=None)

    def __str__(self) -> str:
        n, bad = len(self.findings), self.failures
        lines = [f"{self.title}: {n - len(bad)} of {n} checks passed in {len(self.cases)} cases"]
        if not bad and self.worst is not None:
            w = self.worst
            lines.append(
                f"  closest to its tolerance (error / tolerance = {w.ratio:.3g}): {w.line()}"
            )
        by_case: dict[str, list[Finding]] = {}
        for f in bad:
            by_case.setdefault(f.case, []).append(f)
        for case, fs in by_case.items():
            runs = sorted({(f.rule, f.dtype) for f in fs})
            quantities = ", ".join(dict.fromkeys(f.quantity for f in fs))
            at = ", ".join(f"{r}/{d}" for r, d in runs)
            lines.append(f"  FAILED {case} ({at}): {quantities}")
            worst = max(fs, key=lambda f: f.ratio)
            lines.append(f"    worst: {worst.line()}")
            for h in dict.fromkeys(f.hint for f in fs if f.hint):
                lines.append(f"    hint: {h}")
        return "\n".join(lines)


class CheckError(AssertionError):
    """A check failed; ``.report`` holds every finding, ``str()`` says what to fix."""

    def __init__(self, report: Report):
        super().__init__(str(report))
        self.report = report


def _fmt(x) -> str:
    return np.format_float_scientific(x, precision=6, trim="-") if np.isfinite(x) else str(x)


class Recorder:
    """Adds findings of one (case, rule, dtype) to a report."""

    def __init__(self, report: Report, case: str, rule: str, dtype: str, hint: str = ""):
        self.report, self.case, self.rule, self.dtype, self.hint = report, case, rule, dtype, hint

    def add(self, quantity, passed, error=0.0, ratio=0.0, where="", detail="", hint=None):
        self.report.findings.append(
            Finding(
                self.case,
                self.rule,
                self.dtype,
                quantity,
                bool(passed),
                float(error),
                float(ratio),
                where,
                detail,
                self.hint if hint is None else hint,
            )
        )

    def close(self, quantity, got, want, rtol=0.0, atol=0.0, labels=None, hint=None):
        """``|got - want| <= atol + rtol |want|`` elementwise (NaN never passes)."""
        got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
        if got.shape != np.broadcast_shapes(got.shape, want.shape):
            self.add(quantity, False, np.inf, np.inf, "", f"shape {got.shape}, want {want.shape}")
            return False
        want = np.broadcast_to(want, got.shape)
        with np.errstate(invalid="ignore", divide="ignore"):
            diff = np.where(got == want, 0.0, np.abs(got - want))
            diff = np.where(np.isnan(got) | np.isnan(diff), np.inf, diff)
            allowed = atol + rtol * np.abs(want)
            ratio = np.where(diff == 0, 0.0, np.where(allowed > 0, diff / allowed, np.inf))
        i = np.unravel_index(int(np.argmax(ratio)), ratio.shape) if ratio.size else ()
        worst = float(ratio[i]) if ratio.size else 0.0
        where = _label(labels, i)
        ok = worst <= 1.0
        detail = f"got {_fmt(got[i])}, want {_fmt(want[i])}" if ratio.size else ""
        if not ok and ratio.size > 1:
            detail += f" ({int(np.sum(ratio > 1))} of {ratio.size} elements out of tolerance)"
        self.add(quantity, ok, float(diff[i]) if ratio.size else 0.0, worst, where, detail, hint)
        return ok

    def equal(self, quantity, got, want, labels=None, hint=None):
        return self.close(quantity, got, want, 0.0, 0.0, labels, hint)

    def true(self, quantity, cond, labels=None, detail="", hint=None):
        cond = np.asarray(cond, bool)
        bad = np.argwhere(~cond)
        where = _label(labels, tuple(bad[0])) if bad.size else ""
        ok = not bad.size
        self.add(quantity, ok, 0.0 if ok else np.inf, 0.0 if ok else np.inf, where, detail, hint)
        return ok


def _label(labels, index) -> str:
    """The label of element ``index``: ``labels`` is a callable of the index, or None."""
    if labels is None:
        return f"index {tuple(int(k) for k in index)}" if len(index) else ""
    return labels(index)
