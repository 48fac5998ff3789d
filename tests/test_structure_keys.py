"""Key completeness of the compiled Functions (docs/method.md section 5.1, "Built once per structure"
and "Compiled"): a key must change whenever the graph it stands for changes, or a library built for
one graph is loaded for another, in this process (the QP's `_CACHE`, the interval's lru_cache) and in
every later one (the index of usvx.control.compiled).

The oracle is the graph itself: CasADi's `Function.serialize()` of every Function the key stands for,
which is deterministic for a graph built twice. Each input is varied on its own, from several base
problems, and classified:
- GRAPH:  it changes the graph, so the key must change too;
- NUMBER: it goes in through a Function's inputs (the parameter vector p of `Numbers`, the Hessian's
          nonzeros, the interval's initial state), so the graph and the key stay and the Function's
          outputs change;
- UNUSED: the Functions never see it: graph, key and outputs stay.
The inputs are enumerated from the dataclasses and signatures, so a new field or parameter fails
`test_every_*_input_is_classified` until it is given a kind and a variant here.

Across every problem built in this module, a key met twice must stand for the same serialized graph
(`Registry`), whatever the variant's kind.
"""
from __future__ import annotations

import dataclasses
import inspect
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from usvx.control import mpc
from usvx.control import qp as qp_factory
from usvx.control.mpc import SIZE, MpcProblem, Numbers, TubeMpc
from usvx.control.tube import TubeDesign, design
from usvx.plant import builtin
from usvx.plant.builtin import BuiltinPlant

GRAPH, NUMBER, UNUSED = "graph", "number", "unused"
LAMBDA = np.array([-0.8, -0.7, -0.6])
ERROR_MAX = np.array([2.0, 2.0, 0.8])


class Registry:
    """key -> serialized graph, over everything built in this module: one key, one graph."""

    def __init__(self):
        self.seen: dict = {}

    def add(self, key, graph) -> None:
        first = self.seen.setdefault(key, graph)
        assert first == graph, f"the key {key!r} stands for two different graphs: a library built for one " \
                               "would be loaded for the other (an input of the graph is missing from the key)"


REGISTRY = Registry()


@dataclasses.dataclass
class Recording:
    index: list  # (key, serialized graph) of each by_structure call
    process: list  # the keys TubeMpc gives mpc._functions (its _CACHE's)

    def clear(self) -> None:
        del self.index[:], self.process[:]


@pytest.fixture
def recording(monkeypatch):
    """by_structure in mpc and builtin replaced by a recorder that returns the graph uncompiled, and
    mpc._functions spied on; every process-level cache emptied before and after, so nothing built here
    is reused by another test."""
    rec = Recording([], [])
    functions = mpc._functions

    def record(key, build):
        f = build()
        rec.index.append((key, f.serialize()))
        return f

    def spy(key, *args):
        rec.process.append(key)
        return functions(key, *args)

    monkeypatch.setattr(mpc, "by_structure", record)
    monkeypatch.setattr(builtin, "by_structure", record)
    monkeypatch.setattr(mpc, "_functions", spy)
    monkeypatch.setattr(mpc, "_CACHE", {})
    clear = (builtin._run_interval, builtin._interval_function, builtin._stacked)
    for f in clear:
        f.cache_clear()
    yield rec
    for f in clear:
        f.cache_clear()


# ---------------------------------------------------------------------------------------------- the QP
def _tube(shape: str) -> TubeDesign:
    return design(shape, LAMBDA, np.array([0.02, 0.03, 0.01]), 0.04)


def _problem(**changes) -> MpcProblem:
    pb = MpcProblem(horizon=3, dt=0.5, Q=np.diag([1.0, 2.0, 3.0]), R=np.diag([0.5, 0.6, 0.7]),
                    P=np.diag([4.0, 5.0, 6.0]), Lambda=LAMBDA, error_max=ERROR_MAX,
                    velocity_min=np.array([-1.0, -0.8, -0.5]), velocity_max=np.array([1.2, 0.9, 0.6]),
                    bounds_on="deviation", tube=_tube("box"), terminal_box=np.array([0.3, 0.4, 0.2]))
    return replace(pb, **changes)


FULL = np.array([[2.0, 0.3, 0.1], [0.3, 2.5, 0.2], [0.1, 0.2, 3.0]])
BASES = {  # (problem, solver)
    "box tube": (_problem(), "daqp"),
    "ball tube, absolute bounds, euler, offset-free, full weights": (
        _problem(tube=_tube("ball"), bounds_on="absolute", discretization="euler",
                 compensation=np.array([0.05, 0.04, 0.01]), Q=FULL, R=FULL / 3, P=FULL * 2), "osqp"),
    "nominal": (_problem(tube=None), "hpipm"),
}


def _scaled(W, i, factor):
    W = np.array(W, float)
    W[i, i] *= factor
    return W


def _toggle_offdiagonal(W):
    """W with its (0, 1) pair switched between zero and nonzero: another sparsity pattern."""
    W = np.array(W, float)
    W[0, 1] = W[1, 0] = 0.0 if W[0, 1] else 0.25
    return W


def _weight_variants(name):
    return [
        (name, NUMBER, lambda pb, s: (replace(pb, **{name: _scaled(getattr(pb, name), 1, 1.5)}), s)),
        (name, GRAPH, lambda pb, s: (replace(pb, **{name: _toggle_offdiagonal(getattr(pb, name))}), s)),
        (name, GRAPH, lambda pb, s: (replace(pb, **{name: _scaled(getattr(pb, name), 2, 0.0)}), s)),  # a zero
    ]


def _tube_field(field, kind, value):
    """A variant of one TubeDesign field (not applicable to the nominal MPC)."""
    def vary(pb, s):
        if pb.tube is None:
            return None
        return replace(pb, tube=replace(pb.tube, **{field: value(pb.tube)})), s
    return "tube." + field, kind, vary


def _other_solvers(kind):
    return [("solver", kind, lambda pb, s, o=o: (pb, o) if o != s else None) for o in qp_factory.SOLVERS]


# (input, kind, vary(problem, solver) -> (problem, solver) or None where the variant does not apply)
QP_VARIANTS = [
    ("horizon", GRAPH, lambda pb, s: (replace(pb, horizon=pb.horizon + 1), s)),
    ("dt", NUMBER, lambda pb, s: (replace(pb, dt=0.3), s)),
    *_weight_variants("Q"), *_weight_variants("R"), *_weight_variants("P"),
    ("Lambda", NUMBER, lambda pb, s: (replace(pb, Lambda=LAMBDA * 1.3), s)),
    ("error_max", NUMBER, lambda pb, s: (replace(pb, error_max=ERROR_MAX * 0.9), s)),
    ("velocity_min", NUMBER, lambda pb, s: (replace(pb, velocity_min=pb.velocity_min * 0.7), s)),
    ("velocity_max", NUMBER, lambda pb, s: (replace(pb, velocity_max=pb.velocity_max * 0.7), s)),
    ("bounds_on", GRAPH, lambda pb, s: (replace(pb, bounds_on="deviation" if pb.bounds_on == "absolute"
                                                else "absolute"), s)),
    ("tube", GRAPH, lambda pb, s: (replace(pb, tube=None if pb.tube else _tube("box")), s)),
    _tube_field("shape", GRAPH, lambda t: "ball" if t.shape == "box" else "box"),
    _tube_field("halfwidth", NUMBER, lambda t: t.halfwidth * 1.2),
    _tube_field("initial_box", NUMBER, lambda t: t.initial_box * 1.2),
    _tube_field("w_axes", UNUSED, lambda t: t.w_axes * 2),
    _tube_field("w_norm", UNUSED, lambda t: t.w_norm * 2),
    _tube_field("source", UNUSED, lambda t: "auto" if t.source == "given" else "given"),
    ("terminal_box", NUMBER, lambda pb, s: (replace(pb, terminal_box=pb.terminal_box * 0.5), s)),
    ("discretization", GRAPH, lambda pb, s: (replace(pb, discretization="exact" if pb.discretization == "euler"
                                                     else "euler"), s)),
    ("compensation", GRAPH, lambda pb, s: (replace(pb, compensation=None if pb.compensation is not None
                                                   else np.array([0.05, 0.04, 0.01])), s)),
    ("compensation", NUMBER, lambda pb, s: None if pb.compensation is None
     else (replace(pb, compensation=pb.compensation * 1.5), s)),
    *_other_solvers(GRAPH),
]

E = np.array([0.03, -0.02, 0.01])  # an error at which the initial polytope's bounds are active


def _ref(horizon: int) -> np.ndarray:
    """A reference window (4 x 2N+1: psi_bar, u_bar, v_bar, r_bar) that turns and drifts."""
    n = mpc.window_width(horizon)
    return np.vstack([np.linspace(0.2, 1.1, n), np.full(n, 0.6), np.linspace(0.1, -0.1, n), np.full(n, 0.05)])


@dataclasses.dataclass
class QpBuilt:
    key: tuple  # the key of the process's _CACHE (mpc.structure_key as TubeMpc computes it)
    graphs: tuple  # serialized data, zero, QP and (not for HPIPM) step Functions
    outputs: list  # data(E, _ref(N), p) and the Hessian's nonzeros: what the numbers reach


def qp_built(recording: Recording, pb: MpcProblem, solver: str) -> QpBuilt:
    """TubeMpc(pb, solver) built afresh (an empty _CACHE), with what it was built from and what it gives."""
    mpc._CACHE.clear()
    recording.clear()
    m = TubeMpc(pb, solver)
    fn = m.functions
    structured = fn.run_bounds is not None  # the structured DAQP path (usvx/control/c/tube_qp.c) has two more
    graphs = (fn.data.serialize(), fn.zero.serialize(), fn.qp.serialize(),
              None if fn.step is None else fn.step.serialize(),
              *((fn.bounds.serialize(), fn.dynamics.serialize()) if structured else ()))
    for key, graph in recording.index:  # the index keys of usvx.control.compiled
        REGISTRY.add(("index",) + key, graph)
    names = ["tube_mpc_data", "tube_mpc_zero_feasible"] + (["tube_mpc_dynamics", "tube_mpc_zero_bounds"]
                                                            if structured else [])
    assert sorted(k[0] for k, _ in recording.index) == sorted(names)
    (key,) = recording.process
    REGISTRY.add(("process",) + key, graphs)
    outputs = [np.asarray(v) for v in fn.data(E, _ref(pb.horizon), m.p)]
    return QpBuilt(key, graphs, outputs + [m._h])


def _qp_inputs() -> set[str]:
    names = {f.name for f in dataclasses.fields(MpcProblem)}
    tube = {"tube." + f.name for f in dataclasses.fields(TubeDesign)}
    return names | tube | {"solver"}  # TubeMpc(problem, solver)


def test_every_qp_input_is_classified():
    sig = list(inspect.signature(TubeMpc.__init__).parameters)
    assert sig == ["self", "problem", "solver"], (
        f"TubeMpc takes {sig[1:]}: classify the new parameter in QP_VARIANTS of {__file__}")
    tried = {QP_VARIANTS[case.values[1]][0] for case in _qp_cases()}  # applied to some base
    missing = _qp_inputs() - tried
    assert not missing, (f"inputs of the QP with no variant in {__file__}: {sorted(missing)}. Classify each: "
                         "GRAPH (changes the graph: add it to mpc.structure_key), NUMBER (goes in through "
                         "Numbers.values or the Hessian) or UNUSED, and give it a variant in QP_VARIANTS")
    stale = {name for name, _, _ in QP_VARIANTS} - _qp_inputs()
    assert not stale, f"QP_VARIANTS names inputs that no longer exist: {sorted(stale)}"


def test_the_parameter_vector_has_its_stated_size():
    for pb, _ in BASES.values():
        assert Numbers.values(pb).shape == (SIZE,)


def _qp_cases():
    """(base, variant) for every variant that applies to the base (no solver variant to the base's own)."""
    for base, (pb, solver) in BASES.items():
        for i, (name, kind, vary) in enumerate(QP_VARIANTS):
            if vary(pb, solver) is not None:
                yield pytest.param(base, i, id=f"{base}-{name}-{kind}-{i}")


@pytest.mark.parametrize("base, i", list(_qp_cases()))
def test_the_qp_key_changes_exactly_when_its_graph_does(recording, base, i):
    name, kind, vary = QP_VARIANTS[i]
    pb, solver = BASES[base]
    a = qp_built(recording, pb, solver)
    b = qp_built(recording, *vary(pb, solver))
    changed = a.graphs != b.graphs
    if kind == GRAPH:
        assert changed, f"{name} is classified GRAPH but the graph stayed: classify it NUMBER or UNUSED"
        assert a.key != b.key, f"{name} changes the QP's graph but not mpc.structure_key: add it to the key"
    else:
        assert not changed, (f"{name} is classified {kind.upper()} but changed the graph: pass it through "
                             "Numbers (p) or the Hessian, or classify it GRAPH and add it to mpc.structure_key")
        assert a.key == b.key, f"{name} leaves the graph as it is but changes the key: one build would do"
        if kind == UNUSED:
            assert not _reached(a, b), f"{name} is classified UNUSED but changed the QP's data: classify it NUMBER"


def _reached(a: QpBuilt, b: QpBuilt) -> bool:
    return any(x.shape != y.shape or not np.array_equal(x, y) for x, y in zip(a.outputs, b.outputs))


def test_every_number_reaches_the_qps_data(recording):
    """A NUMBER variant changes the QP's data (A, bounds) or its Hessian in at least one base problem
    (Lambda, say, only tightens a tube's inputs: the nominal QP does not see it), else it is lost on its
    way to the parameter vector."""
    lost = []
    for i, (name, kind, vary) in enumerate(QP_VARIANTS):
        if kind != NUMBER:
            continue
        pairs = [(base, vary(*base)) for base in BASES.values()]
        if not any(_reached(qp_built(recording, *base), qp_built(recording, *varied))
                   for base, varied in pairs if varied is not None):
            lost.append(f"{name} (variant {i})")
    assert not lost, f"classified NUMBER, but the QP's data and Hessian never change with: {lost}"


# ------------------------------------------------------------------------------- the built-in interval
PLANT_BASES = {
    "uncompensated": dict(Lambda=LAMBDA, dt=0.5, substeps=4, compensated=False),
    "compensated": dict(Lambda=LAMBDA, dt=0.5, substeps=4, compensated=True),  # offset_free: d_hat an input
}

# (input, kind, vary(arguments of BuiltinPlant) -> arguments or None)
PLANT_VARIANTS = [
    ("Lambda", GRAPH, lambda a: {**a, "Lambda": a["Lambda"] * 1.3}),
    ("dt", GRAPH, lambda a: {**a, "dt": 0.3}),
    ("substeps", GRAPH, lambda a: {**a, "substeps": 5}),
    ("compensated", GRAPH, lambda a: {**a, "compensated": not a["compensated"]}),
]
D_HAT = np.array([0.01, -0.02, 0.003])  # the compensated plant's d_hat in plant_built (a step input: NUMBER)


def _plant_inputs() -> set[str]:
    return set(inspect.signature(BuiltinPlant.__init__).parameters) - {"self"}


def test_every_interval_input_is_classified():
    tried = {PLANT_VARIANTS[case.values[1]][0] for case in _plant_cases()}  # applied to some base
    missing = _plant_inputs() - tried
    assert not missing, (f"inputs of the built-in plant with no variant in {__file__}: {sorted(missing)}. Classify "
                         "each: GRAPH (add it to builtin._key and the by_structure key of _run_interval), NUMBER "
                         "(an input of the interval's Function) or UNUSED, and give it a variant in PLANT_VARIANTS")
    stale = {name for name, _, _ in PLANT_VARIANTS} - _plant_inputs()
    assert not stale, f"PLANT_VARIANTS names inputs that no longer exist: {sorted(stale)}"


@dataclasses.dataclass
class PlantBuilt:
    key: tuple  # the process's key (BuiltinPlant._key, the lru_cache's)
    index_key: tuple  # the key given to by_structure
    graph: bytes  # the serialized stacked interval
    outputs: np.ndarray  # one interval from a fixed state


def plant_built(recording, args: dict) -> PlantBuilt:
    for f in (builtin._run_interval, builtin._interval_function, builtin._stacked):
        f.cache_clear()
    recording.clear()
    plant = BuiltinPlant(**args)
    (index_key, graph), = recording.index
    REGISTRY.add(("index",) + index_key, graph)
    REGISTRY.add(("process",) + plant._key, graph)
    S = args["substeps"]
    n = 2 * S + 1
    nodes = np.vstack([np.linspace(0, 1, n), np.linspace(0, 0.5, n), np.linspace(0.1, 0.4, n),
                       np.full((1, n), 0.6), np.full((1, n), 0.05), np.full((1, n), 0.02),
                       np.full((1, n), 0.03), np.full((1, n), -0.01), np.full((1, n), 0.002)])
    out = plant.step(np.array([0.05, -0.02, 0.15]), np.array([0.04, -0.01, 0.02]), np.array([0.01, 0.02, -0.01]),
                     1.0, nodes, D_HAT if args["compensated"] else None)
    rows = [out.eta, out.e_bar, out.nu, out.omega, out.w]
    return PlantBuilt(plant._key, index_key, graph, np.vstack(rows))


def _plant_cases():
    for base, args in PLANT_BASES.items():
        for i, (name, kind, vary) in enumerate(PLANT_VARIANTS):
            if vary(args) is not None:
                yield pytest.param(base, i, id=f"{base}-{name}-{kind}-{i}")


@pytest.mark.parametrize("base, i", list(_plant_cases()))
def test_the_interval_key_changes_exactly_when_its_graph_does(recording, base, i):
    name, kind, vary = PLANT_VARIANTS[i]
    args = PLANT_BASES[base]
    a, b = plant_built(recording, args), plant_built(recording, vary(args))
    changed = a.graph != b.graph
    if kind == GRAPH:
        assert changed, f"{name} is classified GRAPH but the interval's graph stayed"
        assert a.key != b.key, f"{name} changes the interval's graph but not builtin._key: add it to the key"
        assert a.index_key != b.index_key, f"{name} changes the interval's graph but not its by_structure key"
    else:
        assert not changed, f"{name} is classified {kind.upper()} but changed the interval's graph"
        assert a.key == b.key and a.index_key == b.index_key, f"{name} leaves the graph but changes the key"
        reached = a.outputs.shape != b.outputs.shape or not np.array_equal(a.outputs, b.outputs)
        assert reached == (kind == NUMBER), f"{name} is classified {kind.upper()}, but the interval's outputs " \
                                            f"{'did not change' if kind == NUMBER else 'changed'}"


def test_a_graph_serializes_the_same_when_built_twice(recording):
    """The oracle's own check: two builds of one problem give one serialized form (else every GRAPH
    variant would pass for the wrong reason)."""
    for pb, solver in BASES.values():
        assert qp_built(recording, pb, solver).graphs == qp_built(recording, pb, solver).graphs
    for args in PLANT_BASES.values():
        assert plant_built(recording, args).graph == plant_built(recording, args).graph
    # and a number baked into a graph does show in its serialized form
    x = ca.SX.sym("x")
    assert ca.Function("f", [x], [2.0 * x]).serialize() != ca.Function("f", [x], [2.0000001 * x]).serialize()
