"""Trace a model's right-hand side into straight-line scalar code, for the compiled backend.

The physics is written once, array-generic (:mod:`tsopt.dynamics.base`). To compile it we run
that same ``rhs`` (and the criterion's ``integrand`` and the model's ``valid``) once on numpy
*object* arrays whose elements are :class:`Sym` nodes: numpy dispatches ``+ - * /`` and its
ufuncs (``np.sin`` calls the element's ``sin`` method) to the nodes, which record the
expression graph, as JAX's tracer does for XLA. The graph is emitted as the source of a
scalar Python function (one assignment per node, shared subexpressions once) that numba
compiles (:mod:`tsopt.integrate.backends.numba.kernels`). Nothing is copied by hand, so the compiled kernel
cannot drift from the model.

The same graph gives the forward-mode derivative code of the forward sensitivities
(:func:`_jvp_source`): one chain rule per op, the values and the rules' factors computed once,
then a loop over the directions of products and sums in real arithmetic, where the complex
step would evaluate the whole model once per direction in complex arithmetic.

Only what a complex-analytic right-hand side may use is traced (see
:mod:`tsopt.dynamics.base`): ``+ - * / **``, ``sin cos tan exp log sqrt arctan tanh``,
and comparisons (for ``valid``). A Python branch on a traced value, or an array
function numpy cannot apply to object arrays, raises :class:`TraceError`; the caller then
uses the numpy backend instead.
"""

from __future__ import annotations

import functools
import hashlib
import operator
from collections.abc import Mapping

import numpy as np
import torch


class TraceError(RuntimeError):
    """The right-hand side uses something the tracer cannot turn into scalar code."""


_BINARY = {"add": "+", "sub": "-", "mul": "*", "div": "/", "pow": "**",
           "gt": ">", "lt": "<", "ge": ">=", "le": "<=", "and": "and", "or": "or"}
_COMPARE = {"gt", "lt", "ge", "le"}
_PYOPS = {"add": operator.add, "sub": operator.sub, "mul": operator.mul, "div": operator.truediv,
          "pow": operator.pow, "gt": operator.gt, "lt": operator.lt, "ge": operator.ge, "le": operator.le,
          "and": operator.and_, "or": operator.or_}
_UNARY = {"sin", "cos", "tan", "exp", "log", "sqrt", "arctan", "tanh"}


class _Graph:
    """The nodes of one trace, hash-consed so that equal subexpressions are one node."""

    def __init__(self) -> None:
        self.nodes: list[tuple] = []
        self.index: dict[tuple, Sym] = {}

    def node(self, op: str, *args) -> Sym:
        key = (op, *((a.id if isinstance(a, Sym) else ("c", a)) for a in args))
        if key not in self.index:
            sym = Sym(self, len(self.nodes))
            self.nodes.append((op, args))
            self.index[key] = sym
        return self.index[key]


def _const(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, float, np.integer, np.floating)):
        return float(v)
    if isinstance(v, torch.Tensor) and v.numel() == 1:
        return float(v.detach().cpu().item())
    raise TraceError(f"cannot trace an operation with {type(v).__name__}")


class Sym:
    """A scalar node of the expression graph (an element of a traced object array)."""

    __slots__ = ("graph", "id")
    __array_priority__ = 1000

    def __init__(self, graph: _Graph, id: int) -> None:
        self.graph, self.id = graph, id

    def _bin(self, op, other, reverse=False):
        if isinstance(other, np.ndarray):  # a numeric or object array against this scalar:
            # elementwise on object arrays (numpy defers ``array * sym`` here, because of
            # ``__array_priority__``, and would otherwise raise)
            me = np.empty((), dtype=object)
            me[()] = self
            a, b = (other.astype(object), me) if reverse else (me, other.astype(object))
            return np.asarray(_PYOPS[op](a, b), dtype=object).view(_Objects)
        other = other if isinstance(other, Sym) else _const(other)
        args = (other, self) if reverse else (self, other)
        return self.graph.node(op, *args)

    def __add__(self, o): return self._bin("add", o)
    def __radd__(self, o): return self._bin("add", o, True)
    def __sub__(self, o): return self._bin("sub", o)
    def __rsub__(self, o): return self._bin("sub", o, True)
    def __mul__(self, o): return self._bin("mul", o)
    def __rmul__(self, o): return self._bin("mul", o, True)
    def __truediv__(self, o): return self._bin("div", o)
    def __rtruediv__(self, o): return self._bin("div", o, True)
    def __pow__(self, o): return self._bin("pow", o)
    def __rpow__(self, o): return self._bin("pow", o, True)
    def __gt__(self, o): return self._bin("gt", o)
    def __lt__(self, o): return self._bin("lt", o)
    def __ge__(self, o): return self._bin("ge", o)
    def __le__(self, o): return self._bin("le", o)
    def __and__(self, o): return self._bin("and", o)
    def __rand__(self, o): return self._bin("and", o, True)
    def __or__(self, o): return self._bin("or", o)
    def __ror__(self, o): return self._bin("or", o, True)
    def __neg__(self): return self.graph.node("neg", self)
    def __pos__(self): return self

    def __bool__(self):
        raise TraceError("the right-hand side branches in Python on a state or parameter value")

    __float__ = __bool__

    def __abs__(self):
        raise TraceError("abs() is not complex-analytic (see tsopt.dynamics.base)")

    # numpy calls these for its ufuncs on object arrays
    def sin(self): return self.graph.node("sin", self)
    def cos(self): return self.graph.node("cos", self)
    def tan(self): return self.graph.node("tan", self)
    def exp(self): return self.graph.node("exp", self)
    def log(self): return self.graph.node("log", self)
    def sqrt(self): return self.graph.node("sqrt", self)
    def arctan(self): return self.graph.node("arctan", self)
    def tanh(self): return self.graph.node("tanh", self)
    def conjugate(self):
        raise TraceError("conjugate is not complex-analytic")


class _Objects(np.ndarray):
    """An object array of :class:`Sym` whose comparisons stay symbolic (numpy's comparison
    ufuncs would convert each element's result to ``bool``)."""

    def _compare(self, other, op):
        return np.frompyfunc(op, 2, 1)(self, other).view(_Objects)

    def __array_function__(self, func, types, args, kwargs):
        # np.all / np.any would convert each element to bool; reduce with & / | instead
        if func in (np.all, np.any):
            op = operator.and_ if func is np.all else operator.or_
            arr = np.asarray(args[0], dtype=object)
            axis = kwargs.get("axis", args[1] if len(args) > 1 else None)
            return np.asarray(np.frompyfunc(op, 2, 1).reduce(arr, axis=axis), dtype=object).view(_Objects)
        return super().__array_function__(func, types, args, kwargs)

    def __gt__(self, o): return self._compare(o, operator.gt)
    def __lt__(self, o): return self._compare(o, operator.lt)
    def __ge__(self, o): return self._compare(o, operator.ge)
    def __le__(self, o): return self._compare(o, operator.le)


def _objects(shape, values) -> _Objects:
    arr = np.empty(shape, dtype=object)
    arr.reshape(-1)[:] = values
    return arr.view(_Objects)


def _leaves(graph: _Graph, name: str, count: int) -> list[Sym]:
    return [graph.node("leaf", name, i) for i in range(count)]


def _as_objects(result, what: str) -> list:
    arr = np.asarray(result, dtype=object)
    if arr.ndim == 2 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 1:
        raise TraceError(f"{what} returned shape {arr.shape}, expected (1, m)")
    return list(arr)


def _expr(graph: _Graph, arg, names: dict[int, str]) -> str:
    if isinstance(arg, Sym):
        return names[arg.id]
    return repr(arg)


def _reachable(graph: _Graph, outputs) -> set[int]:
    needed: set[int] = set()
    stack = [o.id for o in outputs if isinstance(o, Sym)]
    while stack:
        i = stack.pop()
        if i in needed:
            continue
        needed.add(i)
        stack.extend(a.id for a in graph.nodes[i][1] if isinstance(a, Sym))
    return needed


def _leaf(name: str, i: int) -> str:
    return "t" if name == "t" else f"{name}[{i}]"


def _emit(graph: _Graph, outputs: list, leaf=_leaf) -> tuple[list[str], dict[int, str]]:
    """Assignments computing ``outputs`` (reachable nodes only), and the names of the nodes
    (``leaf(name, index)`` names the leaves)."""
    names: dict[int, str] = {}
    lines: list[str] = []
    for i in sorted(_reachable(graph, outputs)):
        _assign(graph, i, names, lines, leaf)
    return lines, names


def _assign(graph: _Graph, i: int, names: dict[int, str], lines: list[str], leaf=_leaf) -> None:
    """Name node ``i`` (its arguments named already) and append its assignment to ``lines``."""
    op, args = graph.nodes[i]
    if op == "leaf":
        names[i] = leaf(*args)
        return
    a = [_expr(graph, x, names) for x in args]
    if op in _COMPARE:  # on the real part, so that complex-step evaluations branch alike
        rhs = f"(({a[0]}).real {_BINARY[op]} ({a[1]}).real)"
    elif op in _BINARY:
        rhs = f"({a[0]} {_BINARY[op]} {a[1]})"
    elif op == "neg":
        rhs = f"(-{a[0]})"
    elif op in _UNARY:
        rhs = f"np.{op}({a[0]})"
    else:  # pragma: no cover - every op created above is listed
        raise TraceError(f"unknown op {op}")
    names[i] = f"v{i}"
    lines.append(f"    v{i} = {rhs}")


def _ext_source(graph: _Graph, outputs: list) -> str:
    lines, names = _emit(graph, outputs)
    body = ["def ext(t, s, p, out):", *lines]
    body += [f"    out[{i}] = {_expr(graph, o, names)}" for i, o in enumerate(outputs)]
    return "\n".join(body)


# -- forward-mode derivative code -------------------------------------------------------------
#: ops whose value is piecewise constant: no tangent
_NO_TANGENT = _COMPARE | {"and", "or"}


def _partials(g: _Graph, op: str, v: Sym, args: tuple, live: set[int]) -> list | None:
    """The chain rule of one node: ``dv = sum(sign * factor * d arg)`` over the arguments
    that carry a tangent (ids in ``live``), as ``[(arg, sign, factor)]``. A factor is a primal
    node (new ones join the graph, shared through its hash-consing: the cos(x) of d sin(x) is
    the cos(x) the model may already compute, and serves every direction), a float, or None
    for 1. None: no rule for ``op`` (the caller keeps the complex step)."""
    a = args[0]
    b = args[1] if len(args) > 1 else None
    da = isinstance(a, Sym) and a.id in live
    db = isinstance(b, Sym) and b.id in live
    node = g.node
    terms: list = []
    if op in ("add", "sub"):
        if da:
            terms.append((a, 1, None))
        if db:
            terms.append((b, 1 if op == "add" else -1, None))
    elif op == "neg":
        terms.append((a, -1, None))
    elif op == "mul":
        if da and db and a.id == b.id:  # x * x: 2 x dx, one product per direction
            terms.append((a, 1, node("mul", 2.0, a)))
        else:
            if da:
                terms.append((a, 1, b))
            if db:
                terms.append((b, 1, a))
    elif op == "div":
        if not db:
            if isinstance(b, Sym):
                terms.append((a, 1, node("div", 1.0, b)))
            elif b != 0:
                terms.append((a, 1, 1.0 / b))
            else:
                return None
        else:  # d(a / b) = (da - v db) / b, the reciprocal once for every direction
            r = node("div", 1.0, b)
            if da:
                terms.append((a, 1, r))
            terms.append((b, -1, node("mul", v, r)))
    elif op == "pow":
        if not isinstance(b, Sym):  # a ** c: c a ** (c - 1)
            c = float(b)
            if c == 1.0:
                terms.append((a, 1, None))
            elif c == 2.0:
                terms.append((a, 1, node("mul", 2.0, a)))
            elif c != 0.0:
                terms.append((a, 1, node("mul", c, node("pow", a, c - 1.0))))
        else:
            if da:  # b a ** (b - 1) da
                terms.append((a, 1, node("mul", b, node("pow", a, node("sub", b, 1.0)))))
            if isinstance(a, Sym):  # a ** b log(a) db
                terms.append((b, 1, node("mul", v, node("log", a))))
            elif float(a) > 0.0:
                terms.append((b, 1, node("mul", v, float(np.log(float(a))))))
            else:  # a constant base <= 0: no real logarithm
                return None
    elif op == "sin":
        terms.append((a, 1, node("cos", a)))
    elif op == "cos":
        terms.append((a, -1, node("sin", a)))
    elif op == "tan":
        terms.append((a, 1, node("add", 1.0, node("mul", v, v))))
    elif op == "exp":
        terms.append((a, 1, v))
    elif op == "log":
        terms.append((a, 1, node("div", 1.0, a)))
    elif op == "sqrt":
        terms.append((a, 1, node("div", 0.5, v)))
    elif op == "arctan":
        terms.append((a, 1, node("div", 1.0, node("add", 1.0, node("mul", a, a)))))
    elif op == "tanh":
        terms.append((a, 1, node("sub", 1.0, node("mul", v, v))))
    else:
        return None
    # one term per argument where both factors are numbers (x + x, x - x: no tangent)
    merged: list = []
    for arg, sign, factor in terms:
        prev = next((k for k, m in enumerate(merged) if m[0].id == arg.id), None)
        if prev is not None and not isinstance(merged[prev][2], Sym) and not isinstance(factor, Sym):
            _, s0, f0 = merged[prev]
            merged[prev] = (arg, 1, s0 * (1.0 if f0 is None else f0) + sign * (1.0 if factor is None else factor))
        else:
            merged.append((arg, sign, factor))
    return [t for t in merged if isinstance(t[2], Sym) or t[2] is None or t[2] != 0.0]


def _term(sign: int, factor, d: str, names: dict[int, str], first: bool) -> str:
    if isinstance(factor, float) and factor < 0:
        sign, factor = -sign, -factor
    if factor is None or factor == 1.0:
        body = d
    elif isinstance(factor, Sym):
        body = f"{names[factor.id]} * {d}"
    else:
        body = f"{factor!r} * {d}"
    if first:
        return body if sign > 0 else f"-({body})"
    return f" + {body}" if sign > 0 else f" - {body}"


def _jvp_leaf(name: str, i: int) -> str:
    return f"p[0, {i}]" if name == "p" else _leaf(name, i)


def _chain_rules(graph: _Graph, outputs: list, constants: frozenset = frozenset()):
    """``(needed, live, rules)`` of ``outputs``: the reachable nodes in order, those carrying a
    tangent, and each one's chain rule (:func:`_partials`; its new factor nodes join the graph,
    hash-consed, so a second call finds the same nodes). None where an op has no rule. The
    parameter leaves ``p[i]`` with ``i`` in ``constants`` carry no tangent (the model's constants:
    no design parameter moves them), nor does the time."""
    needed = sorted(_reachable(graph, outputs))
    live: set[int] = set()
    rules: dict[int, list] = {}
    for i in needed:
        op, args = graph.nodes[i]
        if op == "leaf":
            if args[0] != "t" and not (args[0] == "p" and args[1] in constants):
                live.add(i)
            continue
        if op in _NO_TANGENT or not any(isinstance(a, Sym) and a.id in live for a in args):
            continue
        terms = _partials(graph, op, Sym(graph, i), args, live)
        if terms is None:
            return None
        if terms:
            rules[i] = terms
            live.add(i)
    return needed, live, rules


def _tangent(graph: _Graph, i: int, live: set[int], rules: dict, dn: dict[int, str], names: dict[int, str],
             leaf_tangent) -> str | None:
    """The expression node ``i``'s tangent ``d{i}`` is assigned (``leaf_tangent(name, index)``
    reads a leaf's), recording its name in ``dn``; None where it has none or shares its
    argument's (``x + c``, ``x ** 1``)."""
    op, args = graph.nodes[i]
    if op == "leaf":
        if i not in live:
            return None
        dn[i] = f"d{i}"
        return leaf_tangent(*args)
    if i not in rules:
        return None
    terms = rules[i]
    if len(terms) == 1 and terms[0][1] > 0 and terms[0][2] in (None, 1.0):
        dn[i] = dn[terms[0][0].id]  # x + c, x ** 1: the same tangent
        return None
    dn[i] = f"d{i}"
    return "".join(_term(sign, f, dn[a.id], names, k == 0) for k, (a, sign, f) in enumerate(terms))


def _dual_source(graph: _Graph, outputs: list, n: int, nf: int, constants: frozenset = frozenset()) -> str | None:
    """Source of ``dual(t, s, p, out)``: :func:`_jvp_source`'s function for one direction
    (``p`` is ``(2, n_p)``), emitted in one pass, each node's tangent right after its value
    (and its factors), as dual numbers are. ``jvp`` computes every value and factor first and
    then loops over the directions, so all ~2000 of them stay live across the loop (spilled to
    the stack: the 20-bead tether's jvp costs 3.7x its values with one direction); here a value
    dies when its last value and tangent use is past. Same statements, same arithmetic: the
    output equals ``jvp``'s with one direction bit for bit (tested)."""
    chain = _chain_rules(graph, outputs, constants)
    if chain is None:
        return None
    needed, live, rules = chain
    m1 = n + nf
    names: dict[int, str] = {}
    lines: list[str] = []

    def value(i: int) -> None:  # node i's value, its arguments first (factor nodes come late in id order)
        if i in names:
            return
        for a in graph.nodes[i][1]:
            if isinstance(a, Sym):
                value(a.id)
        _assign(graph, i, names, lines, _jvp_leaf)

    dn: dict[int, str] = {}
    for i in needed:
        value(i)
        for _, _, f in rules.get(i, ()):
            if isinstance(f, Sym):
                value(f.id)
        rhs = _tangent(graph, i, live, rules, dn, names,
                       lambda name, k: f"s[{m1 + k}]" if name == "s" else f"p[1, {k}]")
        if rhs is not None:
            lines.append(f"    d{i} = {rhs}")
    body = ["def dual(t, s, p, out):", *lines]
    body += [f"    out[{i}] = {_expr(graph, o, names)}" for i, o in enumerate(outputs)]
    for i, o in enumerate(outputs):
        d = dn.get(o.id, "0.0") if isinstance(o, Sym) else "0.0"
        body.append(f"    out[{m1 + i}] = {d}")  # [x, q, S, S_q]: S at m1, S_q at m1 + n
    return "\n".join(body)


def _jvp_source(graph: _Graph, outputs: list, n: int, nf: int, constants: frozenset = frozenset()) -> str | None:
    """Source of ``jvp(t, s, p, out)``: the values and the tangents of ``outputs`` in real
    arithmetic, in the layout of the kernel's forward-sensitivity right-hand side.

    Reads the state ``s[:n]``, the state tangent of direction ``j`` at ``s[n + nf + j n:]``,
    the parameters ``p[0]`` and the parameter tangents of direction ``j`` ``p[1 + j]`` (``p``
    is ``(1 + h, n_p)``); writes ``[x', q', S', S_q']``: the ``n + nf`` values, then ``n`` state
    tangents per direction, then ``nf`` integrand tangents per direction. The values and every
    chain-rule factor (cos(x) for d sin(x), 1 / b for d(a / b)) are computed once, the tangent
    loop over the directions is products and sums. None where an op has no rule.
    """
    chain = _chain_rules(graph, outputs, constants)
    if chain is None:
        return None
    needed, live, rules = chain
    factors = [f for terms in rules.values() for _, _, f in terms if isinstance(f, Sym)]
    m1 = n + nf
    lines, names = _emit(graph, list(outputs) + factors, leaf=_jvp_leaf)
    body = ["def jvp(t, s, p, out):", "    h = p.shape[0] - 1", *lines]
    body += [f"    out[{i}] = {_expr(graph, o, names)}" for i, o in enumerate(outputs)]
    body += ["    for j in range(h):", f"        js = {m1} + j * {n}", f"        jq = {m1} + h * {n} + j * {nf}"]
    dn: dict[int, str] = {}
    for i in needed:
        rhs = _tangent(graph, i, live, rules, dn, names,
                       lambda name, k: f"s[js + {k}]" if name == "s" else f"p[1 + j, {k}]")
        if rhs is not None:
            body.append(f"        d{i} = {rhs}")
    for i, o in enumerate(outputs):
        d = dn.get(o.id, "0.0") if isinstance(o, Sym) else "0.0"
        body.append(f"        out[js + {i}] = {d}" if i < n else f"        out[jq + {i - n}] = {d}")
    return "\n".join(body)


class TracedModel:
    """The generated source of a system's extended right-hand side and validity test.

    ``ext(t, s, p, out)`` writes ``[f(t, x, p), F(t, x, f, p)]`` (the state rates and the
    criterion's integrands) for the state ``s[:n]`` and the packed prepared parameters ``p``
    into ``out``; ``valid(s, p)`` is the model's domain test (``True`` where it has none).
    :attr:`jvp_source` is the forward-mode derivative of ``ext`` (see :func:`_jvp_source`).

    Every prepared parameter is a run-time input ``p[i]`` of the code, the model's constants
    included, so one compiled kernel serves every value of them: only the structure (the
    operations) is in the source.

    Attributes:
        source: Python source of both functions (numba-compilable; ``np`` is numpy).
        keys: the prepared parameter names in the order of ``p``.
        constants: the keys that carry no tangent (no design parameter moves them).
        n, nf: state and integrand sizes.
        digest: sha1 of ``source`` and ``constants`` (the compile cache key; the forward-mode
            code is a function of the same graph and constants).

    Args:
        jvp, dual: functions returning :attr:`jvp_source` / :attr:`dual_source`, called on first
            use (None: no forward-mode code).
    """

    def __init__(self, source: str, keys: list[str], n: int, nf: int, jvp=None, dual=None,
                 constants: frozenset = frozenset()) -> None:
        self.source, self.keys, self.n, self.nf = source, keys, n, nf
        self.constants = frozenset(constants)
        tag = "" if not self.constants else "\n# constants: " + ",".join(k for k in keys if k in self.constants)
        self.digest = hashlib.sha1((source + tag).encode()).hexdigest()
        self._jvp, self._dual = jvp, dual

    @functools.cached_property
    def jvp_source(self) -> str | None:
        """Source of ``jvp(t, s, p, out)``, the values and forward-mode tangents of ``ext`` in
        real arithmetic (None where the model uses an op without a derivative rule, or no graph
        was given). Generated on first use: value-only solves never pay for it."""
        return self._jvp() if self._jvp is not None else None

    @functools.cached_property
    def dual_source(self) -> str | None:
        """Source of ``dual(t, s, p, out)``: ``jvp`` for one direction in one pass
        (:func:`_dual_source`), for members that carry one direction each."""
        return self._dual() if self._dual is not None else None

    def pack(self, p: Mapping[str, torch.Tensor], B: int) -> torch.Tensor:
        """``(B, len(keys))`` parameter array for ``B`` members (0-d values are broadcast)."""
        cols = []
        for k in self.keys:
            v = torch.as_tensor(p[k])
            if v.ndim > 1 or (v.ndim == 1 and v.shape[0] not in (1, B)):
                raise TraceError(f"prepared parameter '{k}' has shape {tuple(v.shape)}, not 0-d or (B,)")
            cols.append(v.expand(B) if v.ndim else v.reshape(1).expand(B))
        if not cols:
            return torch.zeros(B, 0, dtype=torch.float64)
        return torch.stack(cols, dim=-1)


def trace(system, criterion, p: Mapping[str, torch.Tensor], constants=()) -> TracedModel:
    """Trace ``system.rhs``, ``criterion.integrand`` and ``system.valid`` at parameters ``p``.

    Args:
        system, criterion: the model and its bound criterion.
        p: the prepared parameters (each a tensor, 0-d or one value per design).
        constants: names in ``p`` that no design parameter moves (their leaves carry no tangent).

    Raises:
        TraceError: when a prepared parameter is not a scalar per design, or the model uses
            an operation the tracer cannot express (the caller falls back to numpy).
    """
    keys = [k for k, v in p.items() if isinstance(v, torch.Tensor) and v.ndim <= 1]
    extra = [k for k in p if k not in keys]
    if extra:
        raise TraceError(f"prepared parameters {extra} are not scalars per design")
    const = frozenset(k for k in keys if k in set(constants))
    const_idx = frozenset(i for i, k in enumerate(keys) if k in const)
    n, nf = system.n_state, criterion.n_integrands
    g = _Graph()
    t = g.node("leaf", "t", 0)
    x = _objects((1, n), _leaves(g, "s", n))
    pl = {k: _objects((1,), [sym]) for k, sym in zip(keys, _leaves(g, "p", len(keys)))}
    try:
        with np.errstate(all="ignore"):
            f = _as_objects(system.rhs(t, x, pl), "rhs")
            F = _as_objects(criterion.integrand(t, x, _objects((1, n), f), pl), "integrand") if nf else []
            ok = system.valid(x, pl)
    except TraceError:
        raise
    except Exception as err:  # an array function numpy cannot run on object arrays, etc.
        raise TraceError(f"{type(err).__name__}: {err}") from err
    outs = f + F
    if len(f) != n or len(F) != nf:
        raise TraceError(f"rhs/integrand gave {len(f)}/{len(F)} components, expected {n}/{nf}")
    body = [_ext_source(g, outs), "", "", "def valid(s, p):"]
    if ok is None:
        body.append("    return True")
    else:
        okl = _as_objects(ok, "valid")
        vlines, vnames = _emit(g, okl)
        body += vlines
        body.append("    return " + " and ".join(f"({_expr(g, o, vnames)})" for o in okl))
    source = "import numpy as np\n\n\n" + "\n".join(body) + "\n"
    return TracedModel(source, keys, n, nf, jvp=lambda: _jvp_source(g, outs, n, nf, const_idx),
                       dual=lambda: _dual_source(g, outs, n, nf, const_idx), constants=const)
