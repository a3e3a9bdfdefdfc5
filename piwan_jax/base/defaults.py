"""Constants used in more than one place, jax-free so that the CLI can read them for its
``choices`` and defaults without importing the numerical stack.

Names live here; what a name loads or builds is owned by the module of that stage
(``controllers`` for controllers, ``train`` for variants, ``plant`` for backends).
"""

from __future__ import annotations

VERSION = "0.2.0"

GRAVITY = 9.81  # m/s^2
PHYSICS_DT = 0.002  # s, the plant's physics step (500 Hz)
SUBSTEPS = 10  # physics steps per control step
CONTROL_DT = PHYSICS_DT * SUBSTEPS  # s, the control period (0.02 s, 50 Hz)
THRUST_TO_WEIGHT = 4.5  # the paper's platform
THRUST_MAX = THRUST_TO_WEIGHT * GRAVITY  # m/s^2, the largest mass-normalised thrust
EPISODE_SECONDS = 20.0  # s, the length of every shipped trajectory

TRAINING_TRAJECTORIES = ("circle", "ellipse", "lemniscate", "lemniscate_t", "spiral")
UNSEEN_TRAJECTORIES = ("warped_ellipse", "lemniscate_e")
TRAJECTORIES = TRAINING_TRAJECTORIES + UNSEEN_TRAJECTORIES

# The training grid: 5 m/s stays an unseen speed.
TRAIN_WIND_X = (0.0, 2.0, 4.0, 6.0)  # m/s
TRAIN_WIND_Y = (-3.0, 0.0, 3.0)  # m/s
TRAIN_WINDS = tuple((vx, vy) for vx in TRAIN_WIND_X for vy in TRAIN_WIND_Y)
# The paper's evaluation wind, and held-out winds none of which is on the training grid.
PAPER_WIND = (5.0, 0.0)  # m/s
TEST_WINDS = ((1.0, 0.0), (3.0, -2.0), (5.0, 0.0), (7.0, 2.0))  # m/s

HEATMAP_TRAJECTORIES = ("spiral", "warped_ellipse", "lemniscate_e")
HEATMAP_WIND_X = (0.0, 2.0, 4.0, 6.0, 8.0)  # m/s
HEATMAP_WIND_Y = (-4.0, -2.0, 0.0, 2.0, 4.0)  # m/s

VARIANTS = ("tcn", "pi-mlp", "pi-tcn", "pi-wan")  # trained models
# Controllers on PI-WAN's model beyond the paper (piwan_jax.estimators.disturbance): its
# residual along the MPC's horizon, and that plus online adaptation to what the vehicle measures.
DERIVED = {"pi-wan-horizon": "pi-wan", "pi-wan-adaptive": "pi-wan"}  # name -> its model
# named controllers of the closed loop; "oracle" is the floor: the MPC's model holds the
# plant's own aerodynamic law, mass and drag scales and the wind of the current instant
# "physics-dob": the basic drag law along the horizon, its wind, bias and coefficients from
# an online filter, and the observer on what it leaves (piwan_jax.estimators.aero_filter)
# "pi-wan-physics": physics-dob with a learned model of what its law leaves, evaluated
# along the horizon too (piwan_jax.estimators.remainder)
PHYSICS_VARIANT = "pi-wan-physics"
CONTROLLERS = ("nom", *VARIANTS, *DERIVED, "dob", "physics-dob", PHYSICS_VARIANT, "oracle")
PAPER_CONTROLLERS = ("nom", *VARIANTS, "dob")  # the paper's six (Table II, heat maps)
# no training seeds (pi-wan-physics: one remainder model, no TCN checkpoint)
UNLEARNED_CONTROLLERS = ("nom", "dob", "physics-dob", PHYSICS_VARIANT, "oracle")

# Sensing profiles (piwan_jax.sim.sensing): "ideal" is the paper's simulation (true state).
SENSING_PROFILES = ("ideal", "mocap", "onboard", "outdoor")
DEFAULT_SENSING = "ideal"

# The plant's body-rate loop (``vehicle.QuadParams.rate_loop``): PX4's PID by default (a real
# autopilot's integrator rejects steady moments); "p" is the proportional loop every result
# before issue 46 was flown with. The model layout does not write the "p" level
# (``layout.model_path``: the models of that loop were trained before the PID existed).
DEFAULT_RATE_LOOP = "pid"
# the plant's aerodynamic law by default (``vehicle.AERO``), the level the model lookup does not
# write
DEFAULT_AERO = "basic"
UNWRITTEN_RATE_LOOP = "p"

# The MPC's reference: "aware" flies the trajectory in the disturbance the MPC is given
# (flatness of a_ref - d); "paper" is the wind-free flatness reference of the paper.
REFERENCES = ("aware", "paper")
DEFAULT_REFERENCE = "aware"

PLANT_BACKENDS = ("mjx", "jax", "nominal")
DEFAULT_BACKEND = "mjx"

# Estimator defaults (N_T, Λ, refresh period in control steps), chosen on the training
# trajectories only (experiments/tune_estimator.py).
ESTIMATOR_N_T = 10
ESTIMATOR_GAIN = 1.0
ESTIMATOR_EVERY = 1
# The derived controllers before tuning (each model directory's ``adaptation.json``, written
# by experiments/tune_adaptation.py, overrides them): the horizon stages the model is
# evaluated at, β on its change along the horizon, the low-pass bandwidth (rad/s) of the
# adaptation on its own error.
HORIZON_POINTS = (0, 6, 12, 19)
HORIZON_GAIN = 0.5
ADAPT_BANDWIDTH = 20.0
# pi-wan-adaptive reads the newest model residual (N_T = 1): its low-pass correction removes
# the model's bias, and averaging would only add lag (training trajectories, twin, ideal:
# 0.026 m with N_T = 1 against 0.043 m with 10, held over the horizon).
ADAPTIVE_N_T = 1
ADAPTATION_FILE = "adaptation.json"  # beside model.json
OBSERVER_FILE = "dob.json"  # the observer's tuned settings, in the checkpoint root
WEIGHTS_FILE = "weights.json"  # the MPC weights tuned per family, in the checkpoint root
WEIGHTS = ("tuned", "paper")  # which MPC weights a controller flies (``mpc_controller``)
ACTUATOR_MODELS = ("off", "on", "best")  # ``--actuator-model``: best reads weights.json
# Each controller flies its better setting on the training cells, at its robustly searched
# weights (issue 61: the model with them flies every controller/law pair better there).
DEFAULT_ACTUATOR_MODEL = "best"

CHECKPOINTS_ENV = "PIWAN_CHECKPOINTS"  # overrides the shipped models when set
# Where `piwan train` and `piwan identify` write without `--out`: a root of the user's own,
# so that no default writes over the shipped `checkpoints/` (fly them with `--models`).
USER_MODELS = "runs/models"

# The batched MPC solves batch-minor (the vector lanes across episodes) from this many
# episodes in a batch on; below it the vmapped single-problem solver is as fast or faster
# (experiments/bench_mpc.py, twin plant, both cores: batch-minor over vmapped 0.8-1.0x at 1
# episode, 0.9-1.2x at 64, 1.7x at 1024).
BATCH_MINOR_FROM = 64

JOIN_TIMEOUT_S = 60.0  # s, for the processes of a multi-process run to meet (piwan_jax.base.hosts)
