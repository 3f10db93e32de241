"""The experiment file: one TOML file describes one run.

.. code-block:: toml

    name = "combined_P6_1kHz"
    description = "funnel P_fb6 + feedforward P_ffw5, online at 1 kHz"
    rate = 1000.0          # Hz
    duration = 15.0        # s
    seed = 0

    [reference]            # y_ref(t): the paper's degree-15 transition
    type = "polynomial"
    y0 = 0.0
    yf = 12.566370614359172
    tf = 10.0

    [bench]                # keys of torsional_bench (defaults documented there)
    preset = "torsional"
    Fc = 2.0

    [controller.feedforward]
    mode = "online"        # or "table"
    f_act = 0.08
    f_fric = 0.16

    [controller.feedback]
    type = "funnel"
    funnel = { type = "exponential", s = 5.0, q = 0.3, c = 0.3 }

Every key, its type, default and accepted range is in :data:`EXPERIMENT`;
``servofunnel validate FILE`` prints the resolved file; the reference of every key is
generated from the schema by :func:`~servofunnel.config.schema.describe`.
"""

from __future__ import annotations

import math

from servofunnel.config.schema import Field, ListOf, Section, Variant
from servofunnel.experiments.excitation import OPEN_LOOP, SIGNAL_SECTIONS
from servofunnel.sim.bench.presets import DRIVE_TRAIN_DEFAULTS, TORSIONAL_DEFAULTS

__all__ = ["EXPERIMENT"]


def _bench_section() -> Section:
    d = {k: v[0] for k, v in TORSIONAL_DEFAULTS.items()}
    u = {k: v[1] for k, v in TORSIONAL_DEFAULTS.items()}

    t = {k: v[0] for k, v in DRIVE_TRAIN_DEFAULTS.items()}

    def num(key, **kw):
        return Field(float, d[key], doc=f"{u[key]}; default from torsional_bench", **kw)

    def dt(key, **kw):
        unit = DRIVE_TRAIN_DEFAULTS[key][1]
        return Field(float, t[key], doc=f"{unit}; drive train, default off or neutral", **kw)

    return Section(
        {
            "preset": Field(
                str,
                "torsional",
                choices=("torsional", "custom"),
                doc="bench preset; 'custom': composed from [model] and the keys below "
                "(servofunnel.experiments.custom)",
            ),
            "sensor_coordinate": Field(
                str, None, doc="custom bench: the coordinate the encoder reads (default: the first)"
            ),
            "I1": num("I1", gt=0),
            "I2": num("I2", gt=0),
            "k": num("k", gt=0),
            "d": num("d", ge=0),
            "gain": num("gain", gt=0),
            "saturation": Field(float, d["saturation"], gt=0, doc="input units (|u| limit)"),
            "lag": Field(
                float, d["lag"], ge=0, le=1.0, doc="s, first-order actuator lag (0: none)"
            ),
            "delay": Field(int, d["delay"], ge=0, le=100, doc="whole samples of transport delay"),
            "Fc": num("Fc", ge=0),
            "Fs": Field(float, None, ge=0, doc="N m, breakaway level (default: Fc)"),
            "vs": num("vs", gt=0),
            "viscous": num("viscous", ge=0),
            "sensor": Field(
                str, d["sensor"], choices=("encoder", "ideal"), doc="measurement chain"
            ),
            "counts_per_rev": Field(float, d["counts_per_rev"], gt=0, doc="encoder counts/rev"),
            "filter": Field(
                str,
                d["filter"],
                choices=("first_order", "butter2", "none"),
                doc="velocity low-pass filter",
            ),
            "cutoff_hz": num("cutoff_hz", gt=0),
            "noise_std": num("noise_std", ge=0),
            "method": Field(
                str,
                d["method"],
                choices=("euler", "heun", "rk3", "rk4"),
                doc="plant integrator (fixed step)",
            ),
            "substeps": Field(int, d["substeps"], ge=1, le=1000, doc="plant substeps per sample"),
            # beyond the paper's model (sim.bench.presets.DRIVE_TRAIN_DEFAULTS), all off
            "rotor_fraction": dt("rotor_fraction", ge=0, lt=1),
            "hub_hz": dt("hub_hz", gt=0),
            "hub_zeta": dt("hub_zeta", ge=0),
            "encoder": Field(
                str, t["encoder"], choices=("flywheel", "rotor"), doc="where the encoder sits"
            ),
            "cog_amplitude": dt("cog_amplitude", ge=0),
            "cog_periods": dt("cog_periods", gt=0),
            "current_loop_hz": Field(
                float, None, gt=0, doc="Hz, second-order current loop instead of lag (optional)"
            ),
            "current_loop_zeta": dt("current_loop_zeta", gt=0, lt=1),
        },
        doc="the simulated bench (servofunnel.sim.bench.torsional_bench: every default's source)",
    )


_REFERENCE = Variant(
    "type",
    {
        "polynomial": Section(
            {
                "y0": Field(float, 0.0, doc="value before t0"),
                "yf": Field(float, 4 * math.pi, doc="value after tf (rad/s for the paper)"),
                "t0": Field(float, 0.0, ge=0, doc="s, start of the transition"),
                "tf": Field(float, 10.0, gt=0, doc="s, end of the transition"),
                "smoothness": Field(int, 7, ge=1, le=12, doc="vanishing derivatives at both ends"),
            },
            doc="smooth polynomial transition (the paper's: smoothness 7, degree 15)",
        ),
        "polynomial_vector": Section(
            {
                "y0": Field(ListOf(float, 1, 12), doc="values before t0, one per output"),
                "yf": Field(ListOf(float, 1, 12), doc="values after tf, one per output"),
                "t0": Field(float, 0.0, ge=0, doc="s, start of the transition"),
                "tf": Field(float, 10.0, gt=0, doc="s, end of the transition"),
                "smoothness": Field(int, 7, ge=1, le=12, doc="vanishing derivatives at both ends"),
            },
            doc="the polynomial transition of a model with several outputs (e.g. a crane's "
            "load position (x, y))",
        ),
        "constant": Section({"value": Field(float, 0.0)}, doc="constant reference"),
        **SIGNAL_SECTIONS,  # sine, multisine, chirp, spline (servofunnel.experiments.excitation)
    },
    default="polynomial",
    doc="the output reference y_ref(t)",
)

_MODEL = Section(
    {
        "I1": Field(float, TORSIONAL_DEFAULTS["I1"][0], gt=0, doc="kg m^2, nominal"),
        "I2": Field(float, TORSIONAL_DEFAULTS["I2"][0], gt=0, doc="kg m^2, nominal"),
        "k": Field(float, TORSIONAL_DEFAULTS["k"][0], gt=0, doc="N m/rad, nominal"),
        "d": Field(float, TORSIONAL_DEFAULTS["d"][0], ge=0, doc="N m s/rad, nominal"),
    },
    doc="the controller's nominal model (may differ from the bench's true values)",
)

_FEEDFORWARD = Section(
    {
        "mode": Field(
            str,
            "online",
            choices=("online", "table", "stable_inversion"),
            doc="online: one Newton step per sample; table: precomputed lookup table; "
            "stable_inversion: the bounded non-causal inverse of a non-minimum-phase output "
            "(a boundary value problem, pre-actuated: the run starts at -T_pre), its feedback "
            "tracking the inverse model's phi1'",
        ),
        "T_pre": Field(
            float, None, ge=0, doc="s, pre-actuation of stable_inversion (default: zero dynamics)"
        ),
        "T_post": Field(
            float, None, ge=0, doc="s, post-actuation of stable_inversion (default: zero dynamics)"
        ),
        "output_lambda": Field(
            float,
            None,
            doc="the nominal output y = phi1' + lambda (phi2' - phi1') of the torsional "
            "feedforward (> 1: non-minimum phase, needs stable_inversion; default: phi1')",
        ),
        "method": Field(
            str,
            "euler",
            choices=("euler", "bdf2", "held"),
            doc="euler, bdf2: the servo-constraint DAE's discretisation; held: the held-input "
            "feedforward (servofunnel.core.feedforward.HeldInputFeedforward: exact at relative "
            "degree 1, the continuous inverse at each sample's midpoint above; modes online "
            "and table; its variant: held_method)",
        ),
        "held_method": Field(
            str,
            "auto",
            choices=("auto", "exact", "midpoint", "midpoint4"),
            doc="with method = 'held' only: auto (exact at relative degree 1, midpoint above), "
            "exact (relative degree 1), midpoint (second order), midpoint4 (fourth order, "
            "relative degree >= 2, reference derivatives up to r + 2)",
        ),
        "compensate": Field(
            str,
            "none",
            choices=("none", "bench"),
            doc="with method = 'held' only: bench = the feedforward knows the actuator's "
            "bench.delay (sent d samples ahead) and first-order bench.lag (inverted: the "
            "command that, through the lag, delivers the held input); not with "
            "bench.current_loop_hz",
        ),
        "table_rate": Field(float, None, gt=0, doc="Hz, rate of the lookup table (default: rate)"),
        "interpolation": Field(str, "hold", choices=("hold", "linear"), doc="table read-out"),
        "f_act": Field(float, 1.0, doc="actuator scale (the paper's P_ffw sets)"),
        "f_fric": Field(float, 0.0, doc="friction offset (the paper's P_ffw sets)"),
        "friction_mode": Field(
            str,
            "constant",
            choices=("constant", "reference"),
            doc="constant offset (paper) or f_fric*sign(y_ref')",
        ),
        "max_iter": Field(int, 10, ge=1, le=100, doc="Newton iterations per step"),
        "tol": Field(float, 1e-10, gt=0, lt=1, doc="Newton residual tolerance"),
        "model": _MODEL,
        "learning": Section(
            {
                "forgetting": Field(
                    float, 0.9995, gt=0, le=1, doc="RLS forgetting factor per sample"
                ),
                "p0": Field(
                    ListOf(float, 2, 2), [0.1, 0.1], gt=0, doc="initial covariance diagonal"
                ),
                "p_max": Field(
                    float, 0.2, gt=0, doc="covariance trace above which forgetting stops"
                ),
                "lower": Field(
                    ListOf(float, 2, 2), [0.0, -1.0], doc="projection lower bounds (f_act, f_fric)"
                ),
                "upper": Field(
                    ListOf(float, 2, 2), [1.0, 1.0], doc="projection upper bounds (f_act, f_fric)"
                ),
                "v_eps": Field(
                    float, 0.5, gt=0, doc="speed below which learning pauses (smooth-sign width)"
                ),
            },
            optional=True,
            doc="learn f_act, f_fric online by RLS, starting from the values above "
            "(servofunnel.core.feedforward.LearningFeedforward; needs a feedback)",
        ),
    },
    optional=True,
    doc="servo-constraint feedforward (absent: no feedforward)",
)

_FUNNEL = Variant(
    "type",
    {
        "exponential": Section(
            {
                "s": Field(float, 5.0, ge=0, doc="psi = s exp(-q t) + c"),
                "q": Field(float, 0.1, ge=0, doc="1/s, decay rate"),
                "c": Field(float, 0.3, gt=0, doc="final radius (inf psi > 0)"),
            }
        ),
        "constant": Section({"c": Field(float, 1.0, gt=0, doc="radius")}),
    },
    default="exponential",
    doc="funnel radius psi(t)",
)


def _relative_degree(default: int) -> Field:
    return Field(
        int,
        default,
        ge=1,
        le=12,
        doc="torsional preset: 1 output phi1' (the paper's), 2 output phi1 (needs sensor = "
        "'ideal'); a custom [model]: the relative degree of its output",
    )


_BANDWIDTH = Field(
    float, None, gt=0, doc="rad/s, derivative observer (default: backward difference)"
)

_FEEDBACK = Variant(
    "type",
    {
        "funnel": Section(
            {
                "funnel": _FUNNEL,
                "on_boundary": Field(
                    str,
                    "saturate",
                    choices=("saturate", "raise"),
                    doc="error on or outside the funnel: saturate the gain "
                    "and flag (the run then ends, see stop_on_exit), or raise",
                ),
                "max_gain": Field(float, 1e3, gt=1, doc="gain cap at the boundary"),
            },
            doc="funnel controller, relative degree one (the paper's)",
        ),
        "sampled_funnel": Section(
            {
                "funnel": _FUNNEL,
                "lam": Field(float, 0.5, gt=0, lt=1, doc="activation threshold lambda"),
                "beta": Field(float, 0.5, gt=0, doc="gain (input units); |u| <= beta/lambda"),
                "relative_degree": _relative_degree(1),
                "bandwidth": _BANDWIDTH,
                "on_boundary": Field(
                    str, "saturate", choices=("saturate", "raise"), doc="error outside the funnel"
                ),
                "max_gain": Field(float, 1e3, gt=1, doc="clamp of alpha inside w_2"),
                "design": Section(
                    {
                        "kappa0": Field(float, gt=0, doc="1/s, drift bound of w_r with u = 0"),
                        "g_min": Field(float, gt=0, doc="high-frequency gain lower bound"),
                        "g_max": Field(float, gt=0, doc="high-frequency gain upper bound"),
                        "on_tau_violation": Field(
                            str,
                            "warn",
                            choices=("warn", "raise", "ignore"),
                            doc="1/rate above the admissible tau_max",
                        ),
                    },
                    optional=True,
                    doc="worst-case design (Lanza et al.): beta from the bounds unless given, "
                    "and the sampling time checked against tau_max",
                ),
            },
            doc="sampled-data funnel controller (Lanza et al., servofunnel.core.feedback.sampled)",
        ),
        "funnel_r": Section(
            {
                "funnel": _FUNNEL,
                "relative_degree": _relative_degree(2),
                "bandwidth": _BANDWIDTH,
                "scale": Field(float, 1.0, gt=0, doc="input scale of u = -scale alpha w_r"),
                "on_boundary": Field(
                    str, "saturate", choices=("saturate", "raise"), doc="error outside the funnel"
                ),
                "max_gain": Field(float, 1e3, gt=1, doc="clamp of every alpha"),
            },
            doc="funnel controller of relative degree r (Berger et al., servofunnel.core.feedback."
            "higher_order), output derivatives estimated",
        ),
    },
    optional=True,
    doc="feedback controller (absent: no feedback)",
)

EXPERIMENT = Section(
    {
        "name": Field(str, "", doc="run name (default: file stem)"),
        "description": Field(str, "", doc="one line"),
        "group": Field(str, "", doc="group in the paper reproduction"),
        "rate": Field(float, gt=0, le=1e6, doc="Hz, control loop rate"),
        "duration": Field(float, 15.0, gt=0, le=3600.0, doc="s"),
        "seed": Field(int, 0, ge=0, doc="noise seed"),
        "stop_on_exit": Field(bool, True, doc="end the run when the error leaves the funnel"),
        "transient": Field(
            ListOf(float, 2, 2),
            None,
            ge=0,
            doc="s, metrics window (default: [0, t_s], t_s the end of a polynomial "
            "reference's transition, else two thirds of the run)",
        ),
        "stationary": Field(
            ListOf(float, 2, 2), None, ge=0, doc="s, metrics window (default: [t_s, duration])"
        ),
        "reference": _REFERENCE,
        "bench": _bench_section(),
        "controller": Section(
            {"feedforward": _FEEDFORWARD, "feedback": _FEEDBACK, "open_loop": OPEN_LOOP},
            doc="u = f_act u_ffw + f_fric + u_fb, or an open-loop command u(t)",
        ),
    },
    doc="one run on the simulated bench",
)
