"""Named plants: the nominal car, the paper's perturbed studies, and the emulated real car.

Each perturbed scenario changes exactly one parameter of the nominal car (Zhao et al., Tab. 1 and
Sec. IV-B); D stays when m changes. ``test-vehicle`` stands in for the real car of Sec. V: the
nominal model plus effects the simulation does not model — a steering actuator with lag and a
lower rate limit, correlated sensor noise on the measured pose (seeded), and a tyre a few percent
off — so that the best simulated θ is not the best on the "car".
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sim_ecu.vehicle import VehicleParams

NOMINAL = VehicleParams()


@dataclass(frozen=True)
class PlantEffects:
    """Unmodelled effects of a real car (all off for the simulation scenarios)."""

    actuator_lag: float = 0.0  # s, first-order steering actuator time constant
    actuator_rate: float | None = None  # rad/s, actuator rate limit (None: ideal)
    pos_noise: float = 0.0  # m, std of the lateral-position measurement noise
    heading_noise: float = 0.0  # rad, std of the heading measurement noise
    noise_tau: float = 0.05  # s, correlation time of the (first-order) measurement noise
    noise_seed: int = 2024


@dataclass(frozen=True)
class Scenario:
    name: str
    params: VehicleParams
    effects: PlantEffects = field(default_factory=PlantEffects)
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
        n.replace(Bf=n.Bf * 0.94, Br=n.Br * 0.96, Df=n.Df * 0.97, Dr=n.Dr * 0.97),
        PlantEffects(
            actuator_lag=0.06, actuator_rate=0.6, pos_noise=0.02, heading_noise=0.002,
            noise_tau=0.05, noise_seed=2024,
        ),
        "emulated real car: nominal + actuator lag/rate limit, sensor noise, tyre −3…6 %",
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
