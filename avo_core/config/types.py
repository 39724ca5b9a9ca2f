"""The kinds of value a setting can take, for the section schemas of :mod:`avo_core.config.schema`.

Each helper returns a pydantic ``PlainValidator`` to put in an ``Annotated`` type
(``dt: Annotated[float, num(gt=0)]``). Its one check converts the value or raises a
``PydanticCustomError`` of type ``avo`` whose message is what was expected ("a number > 0"), so
that :func:`avo_core.config.load_config` can say ``'sim.dt' must be a number > 0``.

Numbers: YAML 1.1 reads ``1.0e3`` or ``1e-3`` (no sign in the exponent, or no dot) as a string,
so a numeric string counts as a number (the code converted settings with ``float()``); true and
false are not numbers; NaN and infinities are refused. An integer takes an integral float
(``3.0``).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from typing import Any

from pydantic import PlainValidator
from pydantic_core import PydanticCustomError

ERROR_TYPE = "avo"


class Kind:
    """A check of one setting: ``kind(value)`` returns the converted value or raises the error
    whose message is ``kind.words``, what the setting must be."""

    def __init__(self, words: str, convert: Callable[[Any], Any]) -> None:
        self.words = words
        self._convert = convert

    def __call__(self, value: Any) -> Any:
        try:
            return self._convert(value)
        except (TypeError, ValueError, _Refused):
            raise PydanticCustomError(ERROR_TYPE, "{expected}", {"expected": self.words}) from None

    def validator(self) -> PlainValidator:
        return PlainValidator(self)


class Refusal(ValueError):
    """A cross-key rule is broken: ``key`` (dotted, within the section) and what to do."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key
        self.message = message


class _Refused(Exception):
    pass


def _refuse() -> Any:
    raise _Refused


def _range_words(gt: float | None, ge: float | None, lt: float | None, le: float | None) -> str:
    low = ("(", gt) if gt is not None else ("[", ge) if ge is not None else None
    high = (")", lt) if lt is not None else ("]", le) if le is not None else None
    if low is not None and high is not None:
        return f" in {low[0]}{low[1]:g}, {high[1]:g}{high[0]}"
    if low is not None:
        return f" {'>' if low[0] == '(' else '>='} {low[1]:g}"
    if high is not None:
        return f" {'<' if high[0] == ')' else '<='} {high[1]:g}"
    return ""


def _in_range(v: float, gt: float | None, ge: float | None, lt: float | None, le: float | None) -> bool:
    return (
        (gt is None or v > gt)
        and (ge is None or v >= ge)
        and (lt is None or v < lt)
        and (le is None or v <= le)
    )


def _as_number(value: Any) -> float:
    """The finite float a setting's value stands for; ValueError when it stands for none."""
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, str)):
        raise ValueError(value)
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(value)
    return v


def number_kind(
    gt: float | None = None, ge: float | None = None, lt: float | None = None, le: float | None = None
) -> Kind:
    def convert(value: Any) -> float:
        v = _as_number(value)
        return v if _in_range(v, gt, ge, lt, le) else _refuse()

    return Kind("a number" + _range_words(gt, ge, lt, le), convert)


def integer_kind(
    gt: int | None = None, ge: int | None = None, lt: int | None = None, le: int | None = None
) -> Kind:
    def convert(value: Any) -> int:
        v = _as_number(value)
        return int(v) if v == int(v) and _in_range(v, gt, ge, lt, le) else _refuse()

    return Kind("an integer" + _range_words(gt, ge, lt, le), convert)


def _plural(words: str) -> str:
    """'a number > 0' -> 'numbers > 0'; 'an integer' -> 'integers'; 'a non-empty string' -> ..."""
    for article in ("a ", "an "):
        if words.startswith(article):
            rest = words[len(article) :].split(" ")
            noun = 1 if rest[0] == "non-empty" else 0
            rest[noun] += "s"
            return " ".join(rest)
    return words


def list_kind(item: Kind, n: int | None = None, min_len: int = 0, unique: bool = False) -> Kind:
    what = item.words if item.words.startswith(("one of", "'")) else _plural(item.words)
    if n is not None:
        words = f"a list of {n} {what}"
    elif min_len > 0:
        words = f"a list of {min_len} or more {what}"
    else:
        words = f"a list of {what}"
    if unique:
        words += ", each at most once"

    def convert(value: Any) -> list[Any]:
        if not isinstance(value, (list, tuple)):
            raise _Refused
        if (n is not None and len(value) != n) or len(value) < min_len:
            raise _Refused
        try:
            out = [item(v) for v in value]
        except PydanticCustomError:
            raise _Refused from None
        if unique and len(set(out)) != len(out):
            raise _Refused
        return out

    return Kind(words, convert)


def _bool(value: Any) -> bool:
    return value if isinstance(value, bool) else _refuse()


def _text(value: Any) -> str:
    return value if isinstance(value, str) and value else _refuse()


def _text_or_int(value: Any) -> str | int:
    if isinstance(value, str) and value:
        return value
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    return _refuse()


BOOL = Kind("true or false", _bool)
TEXT = Kind("a non-empty string", _text)
TEXT_OR_INT = Kind("a non-empty string or an integer", _text_or_int)


def choice_kind(allowed: Sequence[str]) -> Kind:
    options = tuple(allowed)

    def convert(value: Any) -> str:
        return value if isinstance(value, str) and value in options else _refuse()

    return Kind(_options_words(options), convert)


def _options_words(options: Sequence[str]) -> str:
    """'rbf'; 'dense' or 'structured'; one of 'kill', 'stream', 'starve', 'signal'."""
    if len(options) <= 2:
        return " or ".join(repr(a) for a in options)
    return "one of " + ", ".join(repr(a) for a in options)


def nullable_kind(kind: Kind, meaning: str) -> Kind:
    def convert(value: Any) -> Any:
        if value is None:
            return None
        try:
            return kind(value)
        except PydanticCustomError:
            raise _Refused from None

    return Kind(f"{kind.words}, or null ({meaning})", convert)


def one_or_list_kind(item: Kind, n: int) -> Kind:
    many = list_kind(item, n)

    def convert(value: Any) -> Any:
        try:
            return many(value) if isinstance(value, (list, tuple)) else item(value)
        except PydanticCustomError:
            raise _Refused from None

    return Kind(f"{item.words}, or {many.words}", convert)


# ----------------------------------------------------------------------------- the validators
def num(
    gt: float | None = None, ge: float | None = None, lt: float | None = None, le: float | None = None
) -> Any:
    """A finite number, optionally in a range (``num(gt=0)``: > 0; ``num(ge=0, le=1)``: in [0, 1])."""
    return number_kind(gt, ge, lt, le).validator()


def integer(
    gt: int | None = None, ge: int | None = None, lt: int | None = None, le: int | None = None
) -> Any:
    """An integer (``3.0`` counts), optionally in a range."""
    return integer_kind(gt, ge, lt, le).validator()


def boolean() -> Any:
    return BOOL.validator()


def text() -> Any:
    """A non-empty string."""
    return TEXT.validator()


def text_or_int() -> Any:
    """A non-empty string or an integer (a CAN channel can be one)."""
    return TEXT_OR_INT.validator()


def choice(*allowed: str) -> Any:
    """One of the given strings."""
    return choice_kind(allowed).validator()


def numbers_list(n: int | None = None, min_len: int = 0, **bounds: float) -> Any:
    """A list of numbers (``n`` of them, or at least ``min_len``), each in the given range."""
    return list_kind(number_kind(**bounds), n, min_len).validator()


def integers_list(n: int | None = None, min_len: int = 0, **bounds: int) -> Any:
    """A list of integers (``n`` of them, or at least ``min_len``), each in the given range."""
    return list_kind(integer_kind(**bounds), n, min_len).validator()


def texts_list(min_len: int = 0, allowed: Sequence[str] | None = None, unique: bool = False) -> Any:
    """A list of non-empty strings; with ``allowed``, each one of those."""
    item = TEXT if allowed is None else choice_kind(allowed)
    return list_kind(item, None, min_len, unique).validator()


def nullable(kind: Kind, meaning: str) -> Any:
    """``kind`` or null; ``meaning`` says what null does (``"null: off"``)."""
    return nullable_kind(kind, meaning).validator()


def one_or_list(item: Kind, n: int) -> Any:
    """One value for all, or a list of ``n`` of them."""
    return one_or_list_kind(item, n).validator()
