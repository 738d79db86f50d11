"""The master with mock slaves (no FMUs): time, Jacobi delay, Gauss-Seidel order, feedthrough,
errors and teardown."""

from __future__ import annotations

import numpy as np
import pytest

from bipcons.errors import DivergenceError, InputError, SimulationError
from bipcons.orchestrator.algorithm import GaussSeidel, Jacobi
from bipcons.orchestrator.execution import Connection, Execution
from bipcons.orchestrator.manipulators import ProfileSignals
from bipcons.orchestrator.observers import DivergenceMonitor, Recorder


class Mock:
    """A slave per orchestrator.slave's interface. ``kind``:

    ``source``  output ``y`` = number of steps done (no inputs)
    ``delay``   output ``y`` = the input it held over the last step
    ``ft``      output ``y`` = its input, immediately (direct feedthrough); ``s`` = steps done
    """

    def __init__(self, name, kind, log, *, fail_at=None, fail_with=3, raise_at=None):
        self.name, self.kind, self.calls = name, kind, log
        self.inputs = () if kind == "source" else ("u",)
        self.outputs = ("y",) if kind != "ft" else ("y", "s")
        self.n_feedthrough = 1 if kind == "ft" else 0
        self.times, self.state, self.held = [], 0.0, 0.0
        self.fail_at, self.fail_with, self.raise_at = fail_at, fail_with, raise_at
        self.terminated = self.freed = False
        self.get_feedthrough = self._get_ft

    def instantiate(self):
        self.calls.append((self.name, "instantiate"))

    def enter_initialization(self, t0):
        self.t0 = t0

    def exit_initialization(self):
        pass

    def bind(self, outputs, inputs):
        self.out, self.inp = outputs, inputs

    def set_inputs(self):
        self.calls.append((self.name, "set"))
        self.held = float(self.inp[0])
        return 0

    def _get_ft(self):
        if self.kind == "ft":
            self.out[0] = self.held
        return 0

    def get_outputs(self):
        if self.kind == "ft":
            self.out[1] = len(self.times)
        else:
            self.out[0] = self.state
        return 0

    def do_step(self, t, h, _flag):
        self.calls.append((self.name, "step"))
        k = len(self.times)
        if self.raise_at is not None and k == self.raise_at:
            raise ValueError("boom")
        if self.fail_at is not None and k == self.fail_at:
            return self.fail_with
        self.times.append(t)
        self.state = float(k + 1) if self.kind == "source" else self.held
        return 0

    def log_tail(self):
        return "mock says no" if self.fail_at is not None else ""

    def terminate(self):
        self.terminated = True

    def free(self):
        self.freed = True


def chain(algorithm=None, n=3, log=None, **kw):
    log = [] if log is None else log
    slaves = [Mock("src", "source", log)] + [Mock(f"d{i}", "delay", log, **kw.get(f"d{i}", {}))
                                             for i in range(1, n + 1)]
    conns = [Connection(f"{a.name}.y", f"{b.name}.u") for a, b in zip(slaves, slaves[1:])]
    rec = Recorder([f"{s.name}.y" for s in slaves], every=1, capacity=100)
    ex = Execution(slaves, conns, h=0.1, algorithm=algorithm, observers=[rec])
    return ex, slaves, rec, log


def test_step_times_come_from_the_integer_counter():
    ex, slaves, rec, _ = chain(n=1)
    with ex:
        ex.run_until(ex.plan.steps_for(3.0))
    want = [k * 0.1 for k in range(30)]
    assert slaves[0].times == want          # exactly k * h, not an accumulated sum
    assert rec.t[:rec.n].tolist() == [k * 0.1 for k in range(31)]
    assert ex.k == 30


def test_non_multiple_horizon_is_refused():
    ex, *_ = chain(n=1)
    with pytest.raises(SimulationError, match="t_end = 0.25 s is not an integer multiple"):
        ex.plan.steps_for(0.25)


def test_jacobi_delays_one_step_per_connection():
    ex, slaves, rec, _ = chain(Jacobi(), n=3)
    with ex:
        ex.run_until(6)
    y = rec.data[:rec.n]
    np.testing.assert_array_equal(y[:, 0], [0, 1, 2, 3, 4, 5, 6])   # source: steps done
    np.testing.assert_array_equal(y[:, 1], [0, 0, 1, 2, 3, 4, 5])   # one step behind
    np.testing.assert_array_equal(y[:, 3], [0, 0, 0, 0, 1, 2, 3])   # three steps behind


def test_gauss_seidel_order_decides_the_delay():
    ex, slaves, rec, log = chain(GaussSeidel(["src", "d1", "d2", "d3"]), n=3)
    with ex:
        ex.run_until(4)
    y = rec.data[:rec.n]
    np.testing.assert_array_equal(y[:, 3], y[:, 0])                 # fresh outputs all along
    steps = [name for name, what in log if what == "step"]
    assert steps[:4] == ["src", "d1", "d2", "d3"]
    ex, slaves, rec, log = chain(GaussSeidel(["d3", "d2", "d1", "src"]), n=3)
    with ex:
        ex.run_until(4)
    np.testing.assert_array_equal(rec.data[:rec.n, 3], [0, 0, 0, 0, 1])   # reversed: Jacobi-like


def test_gauss_seidel_order_must_name_every_slave():
    ex, *_ = chain(GaussSeidel(["src", "d1"]), n=2)
    with pytest.raises(ValueError, match="must name every slave exactly once"):
        ex.initialize()
    ex.close()


def test_feedthrough_outputs_are_read_after_their_inputs_are_set():
    """src -> ft -> d1: with direct feedthrough, d1 receives src's value of the same step."""
    log = []
    slaves = [Mock("src", "source", log), Mock("ft", "ft", log), Mock("d1", "delay", log)]
    conns = [Connection("src.y", "ft.u"), Connection("ft.y", "d1.u")]
    rec = Recorder(["src.y", "ft.y", "d1.y"], every=1, capacity=10)
    ex = Execution(slaves, conns, h=1.0, observers=[rec])
    assert [[s.name for s in members] for members, _, _ in ex.levels] == [["src", "ft"], ["d1"]]
    with ex:
        ex.run_until(3)
    y = rec.data[:rec.n]
    np.testing.assert_array_equal(y[1:, 2], y[:-1, 0])   # one delay only (d1 holds src(t_k))


def test_feedthrough_cycle_is_an_algebraic_loop():
    log = []
    a, b = Mock("a", "ft", log), Mock("b", "ft", log)
    with pytest.raises(SimulationError, match="algebraic loop .*: a -> b -> a"):
        Execution([a, b], [Connection("a.y", "b.u"), Connection("b.y", "a.u")], h=1.0)


def test_the_step_is_h_and_the_old_keyword_warns_once():
    """The communication step is ``h`` in the master as everywhere (issue 15); ``step=`` still
    works with a DeprecationWarning naming ``h``; both at once are refused."""
    log = []
    src = Mock("src", "source", log)
    with pytest.warns(DeprecationWarning, match=r"Execution\(step=\.\.\.\) is deprecated: use h="):
        ex = Execution([src], [], step=0.5)
    assert ex.h == 0.5
    with pytest.raises(InputError, match="give h= only"):
        Execution([src], [], step=0.5, h=0.5)


def test_connections_are_checked():
    log = []
    src, d = Mock("src", "source", log), Mock("d", "delay", log)
    with pytest.raises(SimulationError, match="input d.u is not connected"):
        Execution([src, d], [], h=1.0)
    with pytest.raises(SimulationError, match="no such output or signal"):
        Execution([src, d], [Connection("src.z", "d.u")], h=1.0)
    with pytest.raises(SimulationError, match="driven twice"):
        Execution([src, d], [Connection("src.y", "d.u"), Connection("src.y", "d.u")], h=1.0)


@pytest.mark.parametrize("algorithm", [Jacobi, GaussSeidel])
def test_error_status_names_time_slave_and_call_and_everything_is_freed(algorithm):
    ex, slaves, rec, _ = chain(algorithm(), n=2, d2={"fail_at": 3})
    with pytest.raises(SimulationError) as e:
        with ex:
            ex.run_until(10)
    assert str(e.value) == "t = 0.300 s: d2 (fmi2DoStep) returned fmi2Error: mock says no"
    assert e.value.time == pytest.approx(0.3) and e.value.instance == "d2"
    assert rec.n == 4                                   # samples up to the failure are kept
    assert all(s.freed for s in slaves)
    assert all(s.terminated for s in slaves if s.name != "d2")  # an errored FMU: free only
    assert not slaves[2].terminated


def test_exception_in_a_slave_is_reported():
    ex, slaves, *_ = chain(n=2, d1={"raise_at": 2})
    with pytest.raises(SimulationError, match=r"t = 0.200 s: d1 \(fmi2DoStep\) raised ValueError: boom"):
        with ex:
            ex.run_until(10)
    assert all(s.freed for s in slaves)


def test_teardown_survives_a_failing_terminate():
    ex, slaves, *_ = chain(n=2)
    ex.initialize()

    def bad():
        raise RuntimeError("no")
    slaves[1].terminate = bad
    errors = ex.close()
    assert errors == ["d1 (terminate): no"]
    assert all(s.freed for s in slaves)


def test_divergence_monitor_names_the_variable():
    log = []
    src = Mock("src", "source", log)
    ex = Execution([src], [], h=0.5, observers=[DivergenceMonitor(2.5)])
    with pytest.raises(DivergenceError, match=r"t = 1.500 s: src.y = 3 exceeds the divergence bound 2.5"):
        with ex:
            ex.run_until(10)
    src2 = Mock("src", "source", [])
    src2.get_outputs = lambda: (src2.out.__setitem__(0, np.nan), 0)[1]
    ex = Execution([src2], [], h=0.5, observers=[DivergenceMonitor(1e6)])
    with pytest.raises(DivergenceError, match=r"t = 0.000 s: src.y = nan is not finite"):
        with ex:
            ex.run_until(2)


def test_manipulator_signals_are_held_over_the_step():
    from bipcons.profiles import Ramp
    log = []
    d = Mock("d", "delay", log)
    sig = ProfileSignals({"fault:d.u": Ramp(0.0, 1.0)}, block=3)   # small block: refills
    rec = Recorder(["d.y", "fault:d.u"], every=1, capacity=20)
    ex = Execution([d], [Connection("fault:d.u", "d.u")], h=0.25, manipulators=[sig],
                   observers=[rec])
    with ex:
        ex.run_until(8)
    np.testing.assert_allclose(rec.data[1:rec.n, 0], 0.25 * np.arange(8))   # f(t_k), held


def test_observers_get_a_read_only_view():
    """Observers see the bus read-only, its names and the time grid, never the slaves."""
    seen = {}

    class Peek:
        every = 1

        def setup(self, view):
            seen["view"] = view

        def observe(self, k, t):
            pass

    src = Mock("s", "source", [])
    ex = Execution([src], [], h=0.5, observers=[Peek()])
    with ex:
        ex.run_until(2)
    view = seen["view"]
    assert not hasattr(view, "slaves") and view.h == 0.5 and view.names == tuple(ex.bus_names)
    with pytest.raises(ValueError, match="read-only"):
        view.bus[0] = 1.0
