"""Named plants: the nominal car, the paper's perturbed studies, and the emulated real car.

Each perturbed scenario changes exactly one parameter of the nominal car (Zhao et al., Tab. 1 and
Sec. IV-B); D stays when m changes. Every simulation scenario models the same steering actuator
and localisation, :data:`SIM_EFFECTS`: an EPS position loop with a 20 ms lag and seeded,
correlated pose noise of an RTK-GNSS/INS (5 mm, 0.5 mrad). Without them the simulated optimum is
the stiffest loop that stays stable — gains at the top of any range, cliff-edged, and useless on a
car — because nothing else in J penalises gain. A scenario's cost of θ is taken over
:data:`NOISE_DAYS` noise realisations ("days"), so that it is the cost of a θ that survives the
noise, not of one realisation. ``test-vehicle`` stands in for the real car of
Sec. V: the nominal model with what the simulation gets wrong — a slower EPS with a rate limit,
noisier localisation on another day, and tyres a few percent off — so that the best simulated θ
is not the best on the "car". The ECU emulator drives every lap on a scenario's day 0, so the
laps of a session are repeatable.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from sim_ecu.vehicle import VehicleParams

NOMINAL = VehicleParams()


@dataclass(frozen=True)
class PlantEffects:
    """Steering-actuator and measurement effects on top of the single-track plant (all off by
    default; the scenarios set :data:`SIM_EFFECTS` or the test vehicle's)."""

    actuator_lag: float = 0.0  # s, first-order steering actuator time constant
    actuator_rate: float | None = None  # rad/s, actuator rate limit (None: ideal)
    pos_noise: float = 0.0  # m, std of the lateral-position measurement noise
    heading_noise: float = 0.0  # rad, std of the heading measurement noise
    noise_tau: float = 0.05  # s, correlation time of the (first-order) measurement noise
    noise_seed: int = 2024

    def on_day(self, day: int) -> PlantEffects:
        """The same effects with day ``day``'s noise realisation (day 0 is this one)."""
        return replace(self, noise_seed=self.noise_seed + 1000 * day) if day else self


#: Noise days a scenario's cost of θ is taken over (``sim_ecu.lap.simulate_scenario``): enough
#: that a θ completing by luck on one realisation is not an optimum, few enough for stage 1.
NOISE_DAYS = 4

#: What every simulation scenario models of the actuator and the sensors (see the module docstring).
SIM_EFFECTS = PlantEffects(actuator_lag=0.02, pos_noise=0.005, heading_noise=0.0005, noise_tau=0.05,
                           noise_seed=2024)


@dataclass(frozen=True)
class Scenario:
    name: str
    params: VehicleParams
    effects: PlantEffects = SIM_EFFECTS
    description: str = ""


#: The emulated real car: the high fidelity of the demo, the console and ``hil-tune lap``.
TEST_VEHICLE = "test-vehicle"


def _scenarios() -> dict[str, Scenario]:
    n = NOMINAL
    d = {
        "nominal": Scenario("nominal", n, description="nominal Golf VII GTI model"),
        "study1": Scenario("study1", n.replace(m=n.m - 300.0), description="m − 300 kg"),
        "study2": Scenario("study2", n.replace(lf=n.lf - 0.1), description="l_f − 0.1 m (l_r kept)"),
        "study3": Scenario(
            "study3", n.replace(Df=n.Df * 1.03, Dr=n.Dr * 1.03), description="D_f, D_r × 1.03"
        ),
    }
    for pct in (1, 5, 10):
        f = 1.0 + pct / 100.0
        d[f"D+{pct}%"] = Scenario(
            f"D+{pct}%", n.replace(Df=n.Df * f, Dr=n.Dr * f), description=f"D_f, D_r × {f:.2f}"
        )
    d[TEST_VEHICLE] = Scenario(
        TEST_VEHICLE,
        n.replace(Bf=n.Bf * 0.97, Br=n.Br * 0.98),
        PlantEffects(
            actuator_lag=0.03, actuator_rate=0.7, pos_noise=0.008, heading_noise=0.0008,
            noise_tau=0.05, noise_seed=2025,
        ),
        "emulated real car: nominal + slower EPS with a rate limit, noisier sensors, tyres 2–3 % softer",
    )
    return d


SCENARIOS: dict[str, Scenario] = _scenarios()
SCENARIO_NAMES = tuple(SCENARIOS)


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(
            f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIO_NAMES)}"
        ) from None


def vehicle_params(name: str) -> VehicleParams:
    """The plant's vehicle parameters for a scenario name."""
    return get_scenario(name).params
