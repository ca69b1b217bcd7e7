"""Python mirrors of the runtime's constraint sets.

Each class checks its data when it is built and renders the Rust expression that
builds the same set in `atrgen_runtime`, so templates never look at class names.
CasADi-free: the data are plain floats.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

from atrgen.errors import ConfigError

__all__ = [
    "Constraint",
    "NoConstraints",
    "Zero",
    "Rectangle",
    "RateLimitedBox",
    "Ball2",
    "BallInf",
    "Ball1",
    "Sphere2",
    "Halfspace",
    "Simplex",
    "FiniteSet",
    "SecondOrderCone",
    "AffineSpace",
    "CartesianProduct",
    "rust_f64",
]

_RT = "atrgen_runtime::constraints"


def rust_f64(x: float) -> str:
    """Render a float as a Rust `f64` literal that round-trips exactly."""
    if math.isnan(x):
        raise ConfigError("value: got NaN, expected a number")
    if math.isinf(x):
        return "f64::INFINITY" if x > 0 else "f64::NEG_INFINITY"
    text = repr(float(x))
    if "e" not in text and "." not in text and "inf" not in text:
        text += ".0"
    return f"{text}_f64"


def _vec(xs: Sequence[float]) -> str:
    return "vec![" + ", ".join(rust_f64(x) for x in xs) + "]"


def _floats(name: str, values: object, *, allow_inf: bool = False, length: int | None = None) -> tuple[float, ...]:
    """Coerce `values` to a tuple of floats, naming `name` in the error."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        raise ConfigError(f"{name}: got {values!r}, expected a sequence of numbers")
    out = []
    for i, v in enumerate(values):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}[{i}]: got {v!r}, expected a number") from None
        if math.isnan(f) or (math.isinf(f) and not allow_inf):
            raise ConfigError(f"{name}[{i}]: got {f}, expected a finite number")
        out.append(f)
    if not out:
        raise ConfigError(f"{name}: got an empty sequence, expected at least one number")
    if length is not None and len(out) != length:
        raise ConfigError(f"{name}: got {len(out)} values, expected {length}")
    return tuple(out)


def _rows(name: str, values: object, what: str) -> tuple[tuple[float, ...], ...]:
    """A non-empty sequence of non-empty float vectors, all of one length (points, matrix rows)."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        raise ConfigError(f"{name}: got {values!r}, expected a sequence of {what}")
    rows = tuple(_floats(f"{name}[{i}]", r) for i, r in enumerate(values))
    if not rows:
        raise ConfigError(f"{name}: got no {what}, expected at least one")
    for i, r in enumerate(rows):
        if len(r) != len(rows[0]):
            raise ConfigError(f"{name}[{i}]: got {len(r)} values, expected {len(rows[0])} like {what}[0]")
    return rows


def _scalar(name: str, value: object, *, positive: bool = False, nonneg: bool = False) -> float:
    try:
        f = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: got {value!r}, expected a number") from None
    if not math.isfinite(f):
        raise ConfigError(f"{name}: got {f}, expected a finite number")
    if positive and f <= 0:
        raise ConfigError(f"{name}: got {f}, expected a number > 0")
    if nonneg and f < 0:
        raise ConfigError(f"{name}: got {f}, expected a number >= 0")
    return f


def _center(name: str, center: object) -> tuple[float, ...] | None:
    return None if center is None else _floats(name, center)


class Constraint(ABC):
    """A closed set the runtime can project onto."""

    @abstractmethod
    def dimension(self) -> int | None:
        """Length of the vectors in the set, or None when it takes any length."""

    @abstractmethod
    def is_convex(self) -> bool:
        """Whether the set is convex (ALM needs a convex C)."""

    @abstractmethod
    def render_rust(self) -> str:
        """A Rust expression of type `Box<dyn atrgen_runtime::constraints::Constraint>`."""

    def is_bounded(self) -> bool:
        """Whether the set is bounded (the ALM's multiplier set Y must be compact); False unless known."""
        return False

    def parameter_length(self) -> int:
        """How many leading entries of the parameter p the set reads (0: none; see RateLimitedBox)."""
        return 0

    def is_separable(self) -> bool:
        """Whether the set is a product of intervals, its projection acting on each entry alone (the runtime's
        `Constraint::is_separable`: per-constraint penalties, the Gauss–Newton direction); False unless known."""
        return False

    def check_dimension(self, n: int, what: str) -> None:
        """Raise ConfigError unless the set can hold vectors of length `n`."""
        d = self.dimension()
        if d is not None and d != n:
            raise ConfigError(f"{what}: {type(self).__name__} has dimension {d}, expected {n}")


@dataclass(frozen=True)
class NoConstraints(Constraint):
    """The whole space."""

    def dimension(self) -> int | None:
        return None

    def is_convex(self) -> bool:
        return True

    def is_separable(self) -> bool:
        return True

    def render_rust(self) -> str:
        return f"Box::new({_RT}::NoConstraints::new())"


@dataclass(frozen=True)
class Zero(Constraint):
    """The set {0}."""

    def dimension(self) -> int | None:
        return None

    def is_convex(self) -> bool:
        return True

    def is_bounded(self) -> bool:
        return True

    def is_separable(self) -> bool:
        return True

    def render_rust(self) -> str:
        return f"Box::new({_RT}::Zero::new())"


@dataclass(frozen=True)
class Rectangle(Constraint):
    """Box {x : xmin <= x <= xmax}; infinite bounds allowed, either side may be None."""

    xmin: tuple[float, ...] | None = None
    xmax: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        xmin = None if self.xmin is None else _floats("Rectangle.xmin", self.xmin, allow_inf=True)
        xmax = None if self.xmax is None else _floats("Rectangle.xmax", self.xmax, allow_inf=True)
        if xmin is None and xmax is None:
            raise ConfigError("Rectangle: got xmin=None and xmax=None, expected at least one bound")
        if xmin is not None and xmax is not None:
            if len(xmin) != len(xmax):
                raise ConfigError(f"Rectangle.xmax: got {len(xmax)} values, expected {len(xmin)} (the length of xmin)")
            for i, (lo, hi) in enumerate(zip(xmin, xmax, strict=True)):
                if lo > hi:
                    raise ConfigError(f"Rectangle.xmin[{i}]: got {lo}, expected <= xmax[{i}] = {hi}")
        for i, lo in enumerate(xmin or ()):
            if lo == math.inf:
                raise ConfigError(f"Rectangle.xmin[{i}]: got inf, expected a value < inf")
        for i, hi in enumerate(xmax or ()):
            if hi == -math.inf:
                raise ConfigError(f"Rectangle.xmax[{i}]: got -inf, expected a value > -inf")
        object.__setattr__(self, "xmin", xmin)
        object.__setattr__(self, "xmax", xmax)

    def dimension(self) -> int | None:
        return len(self.xmin) if self.xmin is not None else len(self.xmax)  # type: ignore[arg-type]

    def is_convex(self) -> bool:
        return True

    def is_separable(self) -> bool:
        return True

    def is_bounded(self) -> bool:
        bounds = (self.xmin, self.xmax)
        return all(b is not None and all(math.isfinite(v) for v in b) for b in bounds)

    def render_rust(self) -> str:
        lo = "None" if self.xmin is None else f"Some({_vec(self.xmin)})"
        hi = "None" if self.xmax is None else f"Some({_vec(self.xmax)})"
        return f"Box::new({_RT}::Rectangle::new({lo}, {hi})?)"


@dataclass(frozen=True)
class RateLimitedBox(Constraint):
    """Inputs of `stages` stages, stage-major (u[k * m + j], m = len(lo) channels), in the box lo <= u_k <= hi and
    changing by at most rate[j] per stage: |u_k,j - u_k-1,j| <= rate[j], u_-1 the previous input, read from
    p[prev_offset : prev_offset + m] before each solve (clamped into the box first; None: stage 0 only boxed).

    lo and hi finite, rate >= 0 (inf: no limit on that channel). The runtime projects onto it exactly."""

    stages: int
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    rate: tuple[float, ...]
    prev_offset: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.stages, bool) or not isinstance(self.stages, int) or self.stages < 1:
            raise ConfigError(f"RateLimitedBox.stages: got {self.stages!r}, expected an integer >= 1")
        lo = _floats("RateLimitedBox.lo", self.lo)
        hi = _floats("RateLimitedBox.hi", self.hi, length=len(lo))
        rate = _floats("RateLimitedBox.rate", self.rate, allow_inf=True, length=len(lo))
        for j, (l, h, r) in enumerate(zip(lo, hi, rate, strict=True)):  # noqa: E741
            if l > h:
                raise ConfigError(f"RateLimitedBox.lo[{j}]: got {l}, expected <= hi[{j}] = {h}")
            if r < 0:
                raise ConfigError(f"RateLimitedBox.rate[{j}]: got {r}, expected a number >= 0 (inf: no limit)")
        off = self.prev_offset
        if off is not None and (isinstance(off, bool) or not isinstance(off, int) or off < 0):
            raise ConfigError(f"RateLimitedBox.prev_offset: got {off!r}, expected an integer >= 0 or None")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        object.__setattr__(self, "rate", rate)

    def dimension(self) -> int | None:
        return self.stages * len(self.lo)

    def is_convex(self) -> bool:
        return True

    def is_bounded(self) -> bool:
        return True

    def parameter_length(self) -> int:
        """How many leading entries of p the set reads (the problem's n_p must be at least this)."""
        return 0 if self.prev_offset is None else self.prev_offset + len(self.lo)

    def render_rust(self) -> str:
        off = "None" if self.prev_offset is None else f"Some({self.prev_offset})"
        return (
            f"Box::new({_RT}::RateLimitedBox::new({self.stages}, {_vec(self.lo)}, {_vec(self.hi)}, "
            f"{_vec(self.rate)}, {off})?)"
        )


@dataclass(frozen=True)
class _RadiusCenterSet(Constraint):
    """The balls and the sphere: a radius > 0 around an optional center (None = the origin, any length).

    Each subclass names its runtime type and whether it is convex; the checks, the dimension and
    the rendering are the same for all four.
    """

    radius: float
    center: tuple[float, ...] | None = None
    _rust_type: ClassVar[str]
    _convex: ClassVar[bool] = True

    def __post_init__(self) -> None:
        kind = self._rust_type
        object.__setattr__(self, "radius", _scalar(f"{kind}.radius", self.radius, positive=True))
        object.__setattr__(self, "center", _center(f"{kind}.center", self.center))

    def dimension(self) -> int | None:
        return None if self.center is None else len(self.center)

    def is_convex(self) -> bool:
        return self._convex

    def is_bounded(self) -> bool:
        return True

    def render_rust(self) -> str:
        c = "None" if self.center is None else f"Some({_vec(self.center)})"
        return f"Box::new({_RT}::{self._rust_type}::new({c}, {rust_f64(self.radius)})?)"


@dataclass(frozen=True)
class Ball2(_RadiusCenterSet):
    """Euclidean ball {x : ||x - center||_2 <= radius} (center None = origin)."""

    _rust_type: ClassVar[str] = "Ball2"


@dataclass(frozen=True)
class BallInf(_RadiusCenterSet):
    """Infinity-norm ball {x : ||x - center||_inf <= radius}."""

    _rust_type: ClassVar[str] = "BallInf"

    def is_separable(self) -> bool:
        return True


@dataclass(frozen=True)
class Ball1(_RadiusCenterSet):
    """1-norm ball {x : ||x - center||_1 <= radius}."""

    _rust_type: ClassVar[str] = "Ball1"


@dataclass(frozen=True)
class Sphere2(_RadiusCenterSet):
    """Euclidean sphere {x : ||x - center||_2 = radius} (not convex)."""

    _rust_type: ClassVar[str] = "Sphere2"
    _convex: ClassVar[bool] = False


@dataclass(frozen=True)
class Halfspace(Constraint):
    """Halfspace {x : <normal, x> <= offset}; the normal must be nonzero."""

    normal: tuple[float, ...]
    offset: float

    def __post_init__(self) -> None:
        normal = _floats("Halfspace.normal", self.normal)
        if all(v == 0.0 for v in normal):
            raise ConfigError(f"Halfspace.normal: got {list(normal)}, expected a nonzero vector")
        # the runtime divides by |normal|^2, computed as below; it rejects one that under- or overflows
        normal_sq = _seq_sum(v * v for v in normal)
        if normal_sq == 0.0 or not math.isfinite(normal_sq):
            raise ConfigError(
                f"Halfspace.normal: got {list(normal)}, expected a vector whose squared norm is a "
                f"finite nonzero double (got {normal_sq}); rescale the normal and the offset"
            )
        object.__setattr__(self, "normal", normal)
        object.__setattr__(self, "offset", _scalar("Halfspace.offset", self.offset))

    def dimension(self) -> int | None:
        return len(self.normal)

    def is_convex(self) -> bool:
        return True

    def render_rust(self) -> str:
        return f"Box::new({_RT}::Halfspace::new({_vec(self.normal)}, {rust_f64(self.offset)})?)"


@dataclass(frozen=True)
class FiniteSet(Constraint):
    """A finite set of points, all of one length (not convex unless it has one point)."""

    points: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", _rows("FiniteSet.points", self.points, "points"))

    def dimension(self) -> int | None:
        return len(self.points[0])

    def is_convex(self) -> bool:
        return len(self.points) == 1

    def is_bounded(self) -> bool:
        return True

    def render_rust(self) -> str:
        pts = ", ".join(_vec(p) for p in self.points)
        return f"Box::new({_RT}::FiniteSet::new(vec![{pts}])?)"


@dataclass(frozen=True)
class _AlphaSet(Constraint):
    """The simplex and the second-order cone: one parameter alpha > 0, any length."""

    alpha: float = 1.0
    _rust_type: ClassVar[str]

    def __post_init__(self) -> None:
        object.__setattr__(self, "alpha", _scalar(f"{self._rust_type}.alpha", self.alpha, positive=True))

    def dimension(self) -> int | None:
        return None

    def is_convex(self) -> bool:
        return True

    def render_rust(self) -> str:
        return f"Box::new({_RT}::{self._rust_type}::new({rust_f64(self.alpha)})?)"


@dataclass(frozen=True)
class Simplex(_AlphaSet):
    """Simplex {x : x >= 0, sum(x) = alpha}, alpha > 0, any length."""

    _rust_type: ClassVar[str] = "Simplex"

    def is_bounded(self) -> bool:
        return True


@dataclass(frozen=True)
class SecondOrderCone(_AlphaSet):
    """Second-order cone {(z, t) : ||z||_2 <= alpha t}, alpha > 0, any length (t is the last entry)."""

    _rust_type: ClassVar[str] = "SecondOrderCone"


@dataclass(frozen=True)
class AffineSpace(Constraint):
    """Affine space {x : A x = b}, A given row-major as `rows` (m x n, full row rank)."""

    rows: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]

    def __post_init__(self) -> None:
        rows = _rows("AffineSpace.rows", self.rows, "rows")
        n = len(rows[0])
        if len(rows) > n:
            raise ConfigError(f"AffineSpace.rows: got {len(rows)} rows of length {n}, expected at most {n} rows")
        b = _floats("AffineSpace.b", self.b, length=len(rows))
        dependent = _first_dependent_row(rows)
        if dependent is not None:
            raise ConfigError(
                f"AffineSpace.rows[{dependent}]: got a row that is (nearly) zero or a combination of the "
                "rows before it, "
                "expected linearly independent rows (full row rank, relative tolerance 1e-10)"
            )
        object.__setattr__(self, "rows", rows)
        object.__setattr__(self, "b", b)

    def dimension(self) -> int | None:
        return len(self.rows[0])

    def is_convex(self) -> bool:
        return True

    def render_rust(self) -> str:
        flat = [v for r in self.rows for v in r]
        return f"Box::new({_RT}::AffineSpace::new({_vec(flat)}, {_vec(self.b)})?)"


def _seq_sum(values: Iterable[float]) -> float:
    """Left-to-right float sum, as Rust's `Iterator::sum` (Python 3.12's sum() compensates)."""
    acc = 0.0
    for v in values:
        acc += v
    return acc


def _first_dependent_row(rows: tuple[tuple[float, ...], ...]) -> int | None:
    """Index of the first row the runtime's `AffineSpace::new` finds dependent, or None.

    The same modified Gram-Schmidt (two passes) in the same floating-point order as the Rust
    code, so both sides agree on borderline matrices: row i is dependent when what is left of it
    after removing the earlier rows has norm <= 1e-10 times its own norm.
    """
    q = [list(r) for r in rows]
    for i, qi in enumerate(q):
        row_norm = math.sqrt(_seq_sum(v * v for v in qi))
        for _pass in range(2):
            for qj in q[:i]:
                r = _seq_sum(x * y for x, y in zip(qi, qj, strict=True))
                qi[:] = [x - r * y for x, y in zip(qi, qj, strict=True)]
        nu = math.sqrt(_seq_sum(v * v for v in qi))
        if nu <= 1e-10 * row_norm:
            return i
        qi[:] = [v / nu for v in qi]
    return None


@dataclass(frozen=True)
class CartesianProduct(Constraint):
    """Product of sets; part k acts on x[segments[k-1]:segments[k]] (segments are end indices)."""

    segments: tuple[int, ...]
    sets: tuple[Constraint, ...] = field(default=())

    def __post_init__(self) -> None:
        segs = tuple(self.segments)
        sets = tuple(self.sets)
        if not segs:
            raise ConfigError("CartesianProduct.segments: got no segments, expected at least one")
        if len(segs) != len(sets):
            raise ConfigError(f"CartesianProduct.sets: got {len(sets)} sets, expected {len(segs)} (one per segment)")
        prev = 0
        for k, (end, s) in enumerate(zip(segs, sets, strict=True)):
            if not isinstance(end, int) or isinstance(end, bool) or end <= prev:
                raise ConfigError(
                    f"CartesianProduct.segments[{k}]: got {end!r}, expected an integer > {prev} (strictly increasing)"
                )
            if not isinstance(s, Constraint):
                raise ConfigError(f"CartesianProduct.sets[{k}]: got {s!r}, expected a constraint set")
            s.check_dimension(end - prev, f"CartesianProduct.sets[{k}]")
            prev = end
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "sets", sets)

    def dimension(self) -> int | None:
        return self.segments[-1]

    def is_convex(self) -> bool:
        return all(s.is_convex() for s in self.sets)

    def is_bounded(self) -> bool:
        return all(s.is_bounded() for s in self.sets)

    def parameter_length(self) -> int:
        return max(s.parameter_length() for s in self.sets)

    def is_separable(self) -> bool:
        return all(s.is_separable() for s in self.sets)

    def render_rust(self) -> str:
        parts = "".join(f".add({end}, {s.render_rust()})?" for end, s in zip(self.segments, self.sets, strict=True))
        return f"Box::new({_RT}::CartesianProduct::new(){parts})"
