"""Airframe parameter sets for the simulator, each number with where it comes from.

Rotor model (both presets): quad-X, PX4 motor order (1 front-right, 2 rear-left, 3 front-left,
4 rear-right; 1 and 2 spin CCW seen from above, 3 and 4 CW). Per rotor, thrust T = k_f w^2 and
drag torque Q = k_m w^2 with w the rotor speed [rad/s]; k_f = T_max / w_max^2 and
k_m = Q_max / w_max^2, so a normalised command u in [0, 1] (w_cmd = sqrt(u) w_max) gives
T = u T_max at steady state: the ESC + thrust curve is taken as linearised (PX4 THR_MDL_FAC
compensation), which is also how PX4 SIH models its rotors. The rotor speed follows its command
through a first-order lag with time constant `motor_tau_s`.

Drag acts on the air-relative velocity v_air = v - wind, world axes, per axis
    F_drag = -k_lin * v_air - k_quad * |v_air| * v_air
(the paper's eq. 2-5 have the linear term k_x, k_y, k_z); the angular damping torque is
-ang_damping * omega (body).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from services.common.flight import GRAVITY, VehicleLimits

# PX4 MPC_THR_MIN (PX4-FACTS.md): the position controller's collective thrust floor, normalised.
PX4_MPC_THR_MIN = 0.12
PX4_MPC_TILTMAX_AIR_DEG = 45.0


@dataclass(frozen=True)
class Airframe:
    """A quad-X airframe. SI units; inertia about body FLU axes, no cross terms."""
    name: str
    mass_kg: float
    ixx: float
    iyy: float
    izz: float
    arm_length_m: float            # centre of mass to rotor axis (the X's half-diagonal)
    rotor_thrust_max_n: float      # per rotor, at w_max
    rotor_torque_max_nm: float     # per rotor drag torque at w_max
    rotor_speed_max_rad_s: float
    motor_tau_s: float             # first-order rotor-speed lag
    drag_lin: tuple[float, float, float]    # k_x, k_y, k_z [N/(m/s)]
    drag_quad: tuple[float, float, float]   # [N/(m/s)^2]
    ang_damping: float             # [N m/(rad/s)]
    rotor_speed_min_rad_s: float = 0.0      # idle speed when armed
    rotor_height_m: float = 0.0    # rotor plane above the centre of mass (lever of in-plane forces)
    source: str = ""

    def __post_init__(self):
        for f in ("mass_kg", "ixx", "iyy", "izz", "arm_length_m", "rotor_thrust_max_n",
                  "rotor_torque_max_nm", "rotor_speed_max_rad_s", "motor_tau_s"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"airframe {self.name!r}: {f} must be a finite number > 0, got {v!r}")
        for f in ("drag_lin", "drag_quad"):
            v = getattr(self, f)
            if len(v) != 3 or any((not math.isfinite(x)) or x < 0 for x in v):
                raise ValueError(f"airframe {self.name!r}: {f} must be 3 finite values >= 0, got {v!r}")
        if not (0.0 <= self.rotor_speed_min_rad_s < self.rotor_speed_max_rad_s):
            raise ValueError(f"airframe {self.name!r}: need 0 <= rotor_speed_min < rotor_speed_max")
        if self.ang_damping < 0:
            raise ValueError(f"airframe {self.name!r}: ang_damping must be >= 0")
        if self.thrust_max_n <= self.mass_kg * GRAVITY:
            raise ValueError(f"airframe {self.name!r}: total thrust {self.thrust_max_n:.2f} N cannot "
                             f"lift {self.mass_kg} kg")

    # Derived quantities -----------------------------------------------------------------------
    @property
    def moment_arm_m(self) -> float:
        """Roll/pitch lever of each rotor in the X: arm * sin(45 deg)."""
        return self.arm_length_m / math.sqrt(2.0)

    @property
    def k_thrust(self) -> float:
        return self.rotor_thrust_max_n / self.rotor_speed_max_rad_s ** 2

    @property
    def k_torque(self) -> float:
        return self.rotor_torque_max_nm / self.rotor_speed_max_rad_s ** 2

    @property
    def thrust_max_n(self) -> float:
        return 4.0 * self.rotor_thrust_max_n

    @property
    def hover_throttle(self) -> float:
        """Normalised collective thrust that holds the nominal mass (PX4's MPC_THR_HOVER)."""
        return self.mass_kg * GRAVITY / self.thrust_max_n

    @property
    def inertia(self) -> np.ndarray:
        return np.array([self.ixx, self.iyy, self.izz])

    def rotor_positions(self) -> np.ndarray:
        """(4, 3) rotor hub positions in FLU body, PX4 quad-X order."""
        a = self.moment_arm_m
        h = self.rotor_height_m
        return np.array([[a, -a, h], [-a, a, h], [a, a, h], [-a, -a, h]])

    def limits(self, thr_min: float = PX4_MPC_THR_MIN,
               tilt_max_deg: float = PX4_MPC_TILTMAX_AIR_DEG) -> VehicleLimits:
        """The limits every position law honours: total thrust range in newtons (thr_min is
        PX4's normalised MPC_THR_MIN times the full thrust) and the tilt limit."""
        if not (0.0 <= thr_min < 1.0):
            raise ValueError(f"thr_min must be in [0, 1), got {thr_min}")
        if not (0.0 < tilt_max_deg < 90.0):
            raise ValueError(f"tilt_max_deg must be in (0, 90), got {tilt_max_deg}")
        return VehicleLimits(mass_kg=self.mass_kg, thrust_max_n=self.thrust_max_n,
                             thrust_min_n=thr_min * self.thrust_max_n,
                             tilt_max_rad=math.radians(tilt_max_deg),
                             drag_lin=tuple(self.drag_lin), drag_quad=tuple(self.drag_quad))

    def perturbed(self, mass_factor: float = 1.0, inertia_factor: float = 1.0) -> "Airframe":
        """The 'true' airframe under model uncertainty (e.g. an undeclared payload)."""
        if mass_factor <= 0 or inertia_factor <= 0:
            raise ValueError("mass_factor and inertia_factor must be > 0")
        return dataclasses.replace(self, mass_kg=self.mass_kg * mass_factor,
                                   ixx=self.ixx * inertia_factor, iyy=self.iyy * inertia_factor,
                                   izz=self.izz * inertia_factor)


def px4_sih_quadx() -> Airframe:
    """PX4 SIH's quadrotor (simulator_sih defaults, read off a running PX4 SITL, PX4-FACTS.md):
    SIH_MASS 1.0 kg; SIH_IXX/IYY/IZZ 0.025/0.025/0.030 kg m^2; SIH_T_MAX 5 N and SIH_Q_MAX
    0.1 N m per rotor; SIH_L_ROLL = SIH_L_PITCH = 0.2 m, which in SIH is the roll/pitch moment
    arm of each rotor, so the X half-diagonal is 0.2 * sqrt(2) m; SIH_KDV 1.0 N/(m/s) linear
    drag, no quadratic drag; SIH_KDW 0.025 N m/(rad/s); SIH_T_TAU 0.05 s.
    SIH has no rotor speed: w_max = 1000 rad/s is assumed (it only sets the rotor-imbalance
    vibration frequency; thrust and torque depend on the command through T_max, Q_max)."""
    return Airframe(
        name="px4_sih_quadx", mass_kg=1.0, ixx=0.025, iyy=0.025, izz=0.030,
        arm_length_m=0.2 * math.sqrt(2.0), rotor_thrust_max_n=5.0, rotor_torque_max_nm=0.1,
        rotor_speed_max_rad_s=1000.0, motor_tau_s=0.05,
        drag_lin=(1.0, 1.0, 1.0), drag_quad=(0.0, 0.0, 0.0), ang_damping=0.025,
        rotor_height_m=0.0, source="PX4 simulator_sih parameter defaults (PX4-FACTS.md)")


def f450_jetson() -> Airframe:
    """A 450-mm-class quadrotor like the paper's (Fig. 2: Pixhawk + Jetson Nano, M8N GPS,
    TF02-Pro lidar). The paper gives no physical parameters, so these are estimates:
    - mass 1.5 kg: F450 frame 0.28 kg, four 2212/920KV motors + ESCs + 10x4.5 props 0.34 kg,
      3S 5000 mAh battery 0.40 kg, Jetson Nano module + carrier + fan 0.25 kg, Pixhawk 0.04,
      M8N 0.03, TF02-Pro 0.05, camera, Wi-Fi adapter, wiring 0.11 kg;
    - inertia 0.015/0.015/0.026 kg m^2: lumped-mass estimate (motors+props at 0.225 m,
      arms as rods, central box 0.15 x 0.15 x 0.1 m with battery and Jetson);
    - arm 0.225 m (450 mm motor-to-motor diagonal);
    - 8.5 N max thrust per rotor: 2212/920KV with 10x4.5 props on 3S (manufacturer thrust
      tables give about 0.85 kg), i.e. thrust/weight 2.3 and hover throttle 0.43;
    - w_max 890 rad/s (about 8500 rpm loaded at 11.1 V);
    - Q_max = 0.016 m x T_max = 0.136 N m (k_m/k_f of 10-inch props, 0.013-0.02 m);
    - motor lag 0.05 s (same as SIH_T_TAU; typical for this motor/prop size);
    - drag: linear (rotor/induced drag) 0.25 N/(m/s) horizontal, 0.35 vertical; quadratic
      0.5 rho Cd A with Cd ~ 1, frontal area 0.05 m^2 -> 0.03, top area 0.1 m^2 -> 0.06;
    - angular damping 0.005 N m/(rad/s) (estimate, small against the rotors' authority);
    - rotor plane 0.04 m above the centre of mass (battery slung under the frame)."""
    return Airframe(
        name="f450_jetson", mass_kg=1.5, ixx=0.015, iyy=0.015, izz=0.026,
        arm_length_m=0.225, rotor_thrust_max_n=8.5, rotor_torque_max_nm=0.136,
        rotor_speed_max_rad_s=890.0, motor_tau_s=0.05,
        drag_lin=(0.25, 0.25, 0.35), drag_quad=(0.03, 0.03, 0.06), ang_damping=0.005,
        rotor_height_m=0.04, source="estimates for a 450-mm Pixhawk + Jetson Nano build (docstring)")


AIRFRAMES = {"px4_sih_quadx": px4_sih_quadx, "f450_jetson": f450_jetson}


def get_airframe(name: str) -> Airframe:
    try:
        return AIRFRAMES[name]()
    except KeyError:
        raise ValueError(f"unknown airframe {name!r}; known: {sorted(AIRFRAMES)}") from None
