"""Parameter rules: each parameter a user gives is checked by one rule, declared once beside the
code that owns it, and named the way the user gave it.

A :class:`Rule` says which values a parameter takes (a type; a range whose ends are open or
closed, and a safety cap from :mod:`lowdim.limits`; or a set of choices) and what it means in
one line. :func:`check` applies it and raises :class:`ParamError`, a ``ValueError`` whose
message names *where* the value came from, as the caller says, and says what to do::

    push_rate must be in (0, 1], got 1.5              # the Python API: the argument
    robustness.push_rate must be in (0, 1], got 1.5   # a reproduce config: the TOML key
    --push-rate must be in (0, 1], got 1.5            # the command line: the option

A library function checks its own arguments once, naming them as its signature does; a layer
above it does not check again but renames the parameters of the error it gets
(:meth:`ParamError.named`): ``lowdim``'s commands by their options
(:func:`lowdim.commands._common.fail`), the TOML loader by its keys.

The rules live with their owners: shared counts (seeds, threads, epochs) and ``d0`` in
:mod:`lowdim.limits`, pushes and noise in :mod:`lowdim.envs.disturbances`, evaluation sizes in
:mod:`lowdim.evaluate`, the calibration's in :mod:`lowdim.robustness`, ARS hyper-parameters on
:class:`lowdim.ars.ARSConfig`'s fields, the mesh analysis's in :mod:`lowdim.analysis.mesh` and
:mod:`lowdim.analysis.metastability`. A dataclass field says which rule checks it with
``field(metadata=ruled(RULE))`` (:func:`rule_of` reads it), so a schema written as dataclasses
(:mod:`lowdim.experiment.config`) has its checks without a second table.

Pure Python: nothing heavy, and no import from the rest of lowdim at module level (every
layer imports it; :func:`check_memory` reads the memory available through :mod:`lowdim._io`).
"""

from __future__ import annotations

import importlib
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import Field, dataclass
from numbers import Integral, Real
from typing import Any

KINDS: tuple[type, ...] = (bool, int, float, str)


class ParamError(ValueError):
    """A parameter value that cannot work; the message names each parameter it is about.

    ``template`` is the message with ``{name}`` where parameter ``name`` (an API argument name)
    is named; ``names`` says how (default: the argument name itself). :meth:`named` gives the
    same error naming them otherwise (a CLI option, a TOML key). ``rule`` and ``value`` are the
    rule broken and the value refused, when one rule was."""

    def __init__(
        self,
        template: str,
        params: Sequence[str] = (),
        names: Mapping[str, str] | None = None,
        *,
        rule: Rule | None = None,
        value: Any = None,
    ) -> None:
        self.template = template
        self.params = tuple(params)
        self.names = {p: (names or {}).get(p, p) for p in self.params}
        self.rule = rule
        self.value = value
        super().__init__(_render(template, self.names))

    def named(self, naming: Callable[[str], str | None] | Mapping[str, str]) -> ParamError:
        """This error with each parameter named by ``naming`` (a function of the argument name,
        or a mapping; a name it gives no answer for stays as it is)."""
        lookup = naming.get if isinstance(naming, Mapping) else naming
        names = {p: lookup(p) or self.names[p] for p in self.params}
        return ParamError(self.template, self.params, names, rule=self.rule, value=self.value)

    def prefixed(self, text: str) -> ParamError:
        """This error after ``text`` (``"evaluation: "``), still renamable."""
        return ParamError(
            escape(text) + self.template, self.params, self.names, rule=self.rule, value=self.value
        )

    def __reduce__(self) -> Any:  # process pools and Ray send errors across processes
        return (_rebuild, (self.template, self.params, self.names, self.rule, self.value))


def _rebuild(template: str, params: tuple, names: dict, rule: Any, value: Any) -> ParamError:
    return ParamError(template, params, names, rule=rule, value=value)


_PLACEHOLDER = re.compile(r"\{\{|\}\}|\{([^{}]*)\}")


def _render(template: str, names: Mapping[str, str]) -> str:
    def name(match: re.Match[str]) -> str:
        if match[1] is None:
            return match[0][0]  # "{{" or "}}"
        return names[match[1]]

    return _PLACEHOLDER.sub(name, template)


def escape(text: str) -> str:
    """``text`` taken literally inside a :class:`ParamError` template."""
    return str(text).replace("{", "{{").replace("}", "}}")


@dataclass(frozen=True)
class Rule:
    """The values one parameter takes.

    ``kind`` is ``bool``, ``int``, ``float`` or ``str``. An ``int`` is a whole number (numpy's
    too; never a bool or a float such as 2.0); a ``float`` any finite real number (ints
    accepted, returned as floats). ``low``/``high`` bound it, each end closed unless
    ``low_open``/``high_open``; ``limit`` is a safety cap above every sensible value (from
    :mod:`lowdim.limits`), refused as "at most ...". ``choices`` lists the values of a ``str``,
    or is a function returning them (a registry's names, read when a value is checked).
    ``meaning`` is one line for documentation; ``hint``, when given, ends every refusal with
    what to do instead."""

    name: str
    kind: type
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    limit: float | None = None
    choices: tuple[Any, ...] | Callable[[], tuple[Any, ...]] = ()
    meaning: str = ""
    hint: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise TypeError(f"a rule's kind is one of bool, int, float, str; got {self.kind!r}")

    def check(self, value: Any, where: str | None = None) -> Any:
        """:func:`check` with this rule."""
        return check(self, value, where)

    def options(self) -> tuple[Any, ...]:
        """The choices now (a registry's, when ``choices`` is a function)."""
        return tuple(self.choices() if callable(self.choices) else self.choices)

    def describe(self) -> str:
        """What the rule accepts, in words: ``an integer >= 1 (at most 1024)``."""
        text = self._expected()
        if self.limit is not None:
            text += f" (at most {_number(self.limit)})"
        return text

    def interval(self) -> str:
        """The range in interval notation, e.g. ``(0, 1]`` or ``[1, inf)``."""
        low = "-inf" if self.low is None else _number(self.low)
        high = "inf" if self.high is None else _number(self.high)
        left = "(" if self.low_open or self.low is None else "["
        right = ")" if self.high_open or self.high is None else "]"
        return f"{left}{low}, {high}{right}"

    def _expected(self) -> str:
        if self.kind is bool:
            return "true or false"
        if self.options():
            names = [str(c) for c in self.options()]
            if len(names) == 2:
                return f"{names[0]} or {names[1]}"
            return "one of " + ", ".join(names)
        if self.kind is str:
            return "a string"
        if self.kind is int:
            text = "an integer"
            if self.low is not None:
                text += f" {'>' if self.low_open else '>='} {_number(self.low)}"
            if self.high is not None:
                text += f" and {'<' if self.high_open else '<='} {_number(self.high)}"
            return text
        if self.low is not None and self.high is not None:
            return f"in {self.interval()}"
        return f"a finite number{self._bound()}"

    def _bound(self) -> str:
        """A one-sided float range: ``" > 0"``, ``" >= 1e-06"`` or ``""``."""
        if self.low is not None:
            return f" {'>' if self.low_open else '>='} {_number(self.low)}"
        if self.high is not None:
            return f" {'<' if self.high_open else '<='} {_number(self.high)}"
        return ""

    def _in_range(self, x: float) -> bool:
        if self.low is not None and (x <= self.low if self.low_open else x < self.low):
            return False
        if self.high is not None and (x >= self.high if self.high_open else x > self.high):
            return False
        return True


def check(rule: Rule, value: Any, where: str | None = None) -> Any:
    """``value`` if ``rule`` accepts it (an int as ``int``, a number as ``float``), else a
    :class:`ParamError` naming ``where`` (default: the rule's name, the API argument)."""
    return _check(rule, value, where or rule.name)


def _check(rule: Rule, value: Any, param: str, item: str = "") -> Any:
    """:func:`check`, the parameter named ``{param}`` followed by ``item`` (``[2]``)."""

    def refuse(expected: str) -> ParamError:
        hint = f"; {rule.hint}" if rule.hint else ""
        return ParamError(
            f"{{{param}}}{item} must be {expected}, got {escape(_shown(value) + hint)}",
            (param,),
            rule=rule,
            value=value,
        )

    expected = rule._expected()
    if rule.kind is bool:
        if not isinstance(value, bool):
            raise refuse(expected)
        return value
    if rule.kind is str:
        choices = rule.options()
        if not isinstance(value, str) or (choices and value not in choices):
            raise refuse(expected)
        return value
    if rule.kind is int:
        if isinstance(value, bool) or not isinstance(value, Integral):
            raise refuse(expected)
        number: float = int(value)
    else:
        if isinstance(value, bool) or not isinstance(value, Real):
            raise refuse(
                f"a number {expected}" if expected.startswith("in ") else f"a number{rule._bound()}"
            )
        number = float(value)
        if not math.isfinite(number):
            raise refuse(expected)
    if not rule._in_range(number):
        raise refuse(expected)
    if rule.limit is not None and number > rule.limit:
        raise refuse(f"at most {_number(rule.limit)}")
    return number


def check_items(
    rule: Rule, values: Any, where: str | None = None, *, min_items: int = 0, unique: bool = True
) -> tuple[Any, ...]:
    """A list of values each of which ``rule`` accepts (item ``i`` named ``where[i]``), at
    least ``min_items`` of them and, with ``unique``, none twice; as a tuple."""
    param = where or rule.name

    def refuse(problem: str, value: Any) -> ParamError:
        return ParamError(f"{{{param}}} {escape(problem)}", (param,), rule=rule, value=value)

    if not isinstance(values, list | tuple):
        raise refuse(f"must be a list, each {rule.describe()}; got {_shown(values)}", values)
    items = tuple(_check(rule, value, param, f"[{i}]") for i, value in enumerate(values))
    if len(items) < min_items:
        raise refuse(f"is empty; give at least {min_items} ({rule.describe()})", values)
    if unique:
        seen: set[Any] = set()
        for item in items:
            if item in seen:
                raise refuse(f"lists {_shown(item)} twice", values)
            seen.add(item)
    return items


# ---------------------------------------------------------------------- rules on dataclasses


def ruled(rule: Rule | str, *, many: bool = False, min_items: int = 0) -> dict[str, Any]:
    """Field metadata saying which rule checks the field: a :class:`Rule`, or
    ``"module:NAME"`` for one whose module is imported only when it is needed (the mesh
    analysis's, which import scipy). ``many``: the field is a list of such values, at least
    ``min_items`` of them, each once."""
    return {"rule": rule, "many": many, "min_items": min_items}


def rule_of(f: Field) -> Rule | None:
    """The rule that field ``f`` (of a dataclass) names with :func:`ruled`, or None."""
    rule = f.metadata.get("rule")
    if isinstance(rule, str):
        module, _, name = rule.partition(":")
        rule = getattr(importlib.import_module(module), name)
    return rule


def check_field(f: Field, value: Any, where: str | None = None) -> Any:
    """``value`` checked by field ``f``'s rule (each item, for a list field)."""
    rule = rule_of(f)
    if rule is None:
        raise TypeError(f"field {f.name} has no rule")
    if f.metadata.get("many"):
        return check_items(rule, value, where or f.name, min_items=f.metadata["min_items"])
    return check(rule, value, where or f.name)


def check_memory(nbytes: float, what: str, remedy: str, params: Sequence[str]) -> None:
    """:func:`lowdim._io.check_fits_in_memory` raising a :class:`ParamError` whose ``remedy``
    names ``params`` (``"use fewer {episodes} or {steps}"``), so each caller names them."""
    from lowdim._io import check_fits_in_memory  # the one import from lowdim, when used

    try:
        check_fits_in_memory(nbytes, what, "\0")
    except ValueError as exc:
        raise ParamError(escape(str(exc)).replace("\0", remedy), params) from None


# ---------------------------------------------------------------------------------- helpers


def _number(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def short_int(value: int) -> str:
    """``value`` in at most about 20 characters (a count typed as 10**400 has 401 digits)."""
    text = str(int(value))
    if len(text) <= 20:
        return text
    return f"{text[0]}.{text[1:3]}e{len(text) - 1}"


def _shown(value: Any) -> str:
    """``value`` in at most about 60 characters."""
    if isinstance(value, Integral) and not isinstance(value, bool):
        return short_int(value)
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
