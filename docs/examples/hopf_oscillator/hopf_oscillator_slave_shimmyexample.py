"""A known-answer plant for the CBC master: an oscillator with a subcritical Hopf point and a fold.

    x'' + w0^2 x + kappa x^3 = (mu + beta E - gamma E^2) x' + u,     E = x^2 + (x'/w0)^2

With beta, gamma > 0 the equilibrium loses stability at mu = 0 (subcritical Hopf); an unstable and
a stable limit cycle coexist for mu_fold < mu < 0 (averaging: mu_fold ~ -beta^2/(4 gamma)) and
meet in a fold of cycles. The cubic stiffness kappa makes the cycles non-circular and their
frequency amplitude-dependent (with kappa = 0 the circles E = const would be exact solutions),
so the reference is computed by shooting (tests/hopf_reference.py), and a one-harmonic CBC target
is not exactly non-invasive. The names (x, v, u, mu) differ from the tyre FMU's on purpose: the master
must find everything from the rig file. Integrated with fixed-step RK4 inside each step.
"""
import math

from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Status


class HopfOscillator(Fmi2Slave):
    author = "shimmy-cbc"
    description = "van der Pol type oscillator with quintic damping: subcritical Hopf and fold of cycles"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.w0 = 2 * math.pi
        self.beta = 2.0
        self.gamma = 1.0
        self.kappa = 15.0
        self.mu = -0.5
        self.h = 1e-3
        self.u = 0.0
        self.x = 0.0
        self.v = 0.0
        self._bad = None
        out = dict(causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                   initial=Fmi2Initial.exact)
        fixed = dict(causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed)
        self.register_variable(Real("u", causality=Fmi2Causality.input, variability=Fmi2Variability.continuous,
                                    description="forcing (control) input"))
        self.register_variable(Real("x", description="displacement", **out))
        self.register_variable(Real("v", description="velocity", **out))
        self.register_variable(Real("mu", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable,
                                    description="bifurcation parameter"))
        for name in ("w0", "beta", "gamma", "kappa", "h"):
            self.register_variable(Real(name, **fixed))

    def exit_initialization_mode(self):
        # the states are outputs with initial="exact": their start values are the initial conditions
        self.x, self.v = float(self.x), float(self.v)
        if not (self.h > 0 and self.w0 > 0):
            self._bad = f"parameter h={self.h} and w0={self.w0} must be > 0"
            self.log(self._bad, Fmi2Status.error)

    def _f(self, x, v, u):
        E = x * x + (v / self.w0) ** 2
        return v, -self.w0 ** 2 * x - self.kappa * x ** 3 + (self.mu + self.beta * E - self.gamma * E * E) * v + u

    def do_step(self, current_time, step_size):
        if self._bad:
            return False
        try:
            n = max(1, math.ceil(step_size / self.h - 1e-9))
            h = step_size / n
            x, v, u = self.x, self.v, self.u
            for _ in range(n):
                k1 = self._f(x, v, u)
                k2 = self._f(x + 0.5 * h * k1[0], v + 0.5 * h * k1[1], u)
                k3 = self._f(x + 0.5 * h * k2[0], v + 0.5 * h * k2[1], u)
                k4 = self._f(x + h * k3[0], v + h * k3[1], u)
                x += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
                v += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            if not (math.isfinite(x) and math.isfinite(v)):
                raise FloatingPointError("state became non-finite")
            self.x, self.v = x, v
            return True
        except Exception as e:  # noqa: BLE001 - never let an exception reach the FMI wrapper
            self._bad = str(e)
            self.log(f"doStep failed: {e}", Fmi2Status.error)
            return False

    def _get_fmu_state(self):
        return {"x": self.x, "v": self.v, "u": self.u, "mu": self.mu, "bad": self._bad}

    def _set_fmu_state(self, state):
        self.x, self.v, self.u, self.mu, self._bad = state["x"], state["v"], state["u"], state["mu"], state["bad"]
