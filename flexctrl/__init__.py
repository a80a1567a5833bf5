"""flexctrl: from a finite-element model of a flexible robot arm to a verified controller.

The public names are re-exported lazily (PEP 562): ``import flexctrl`` loads
nothing heavy, and ``flexctrl.plan_move`` imports CasADi only when first used,
so the command line and light scripts start quickly.
"""

from __future__ import annotations

import importlib
import sys
import types

__version__ = "0.1.0"

#: Where each public name lives: module -> names.
_EXPORTS = {
    "errors": ("RequestError",),
    "model": ("Arm", "ControlSpec", "Damping", "ModelFileError", "Scenario", "Segment", "bundled_model",
        "load_arm"),
    "torque": ("TorqueProfile", "sample_torque"),
    "elements": ("element_mass", "element_stiffness", "hermite_shape", "hermite_shape_dd"),
    "fe": ("OUTPUTS", "OUTPUT_UNITS", "FEModel", "assemble", "deflection_curve"),
    "modal": ("DENSE_LIMIT", "ModalResult", "modal_analysis"),
    "newmark": ("ModalPropagator", "Newmark", "modal_amplification", "newmark_parameters"),
    "simulation": ("SimulationResult", "auto_method", "simulate", "time_grid"),
    "nl_model": ("NONLINEAR_OUTPUTS", "NonlinearModel", "nonlinear_model", "spinning_frequencies"),
    "nl_stepper": ("NewtonError",),
    "linearity": ("linearity_verdict",),
    "nonlinear": ("NonlinearResult", "simulate_nonlinear"),
    "theory": ("uniform_arm_frequencies",),
    "design": ("SENSOR_SETS", "Design", "Observer", "Regulator", "design_controller", "kalman", "roll_off_filter",
        "truncated_band_variance", "with_input_filter", "lqg", "lqr", "lqr_weights", "luenberger",
        "sensor_names", "state_feedback"),
    "loop": ("FullOrderLoop", "LoopAnalysis", "full_order_loop", "full_order_poles", "loop_analysis"),
    "stability": ("Verdict", "closed_loop_verdict", "damping_margin", "with_modal_damping"),
    "planner": ("Plan", "bangbang_plan", "input_shaped_plan", "plan_move", "shaper_impulses"),
    "closed_loop": ("ClosedLoopResult", "PlantSwitch", "SampledController", "SampledPlant", "SwitchState",
        "simulate_closed_loop", "simulate_switched_loop"),
    "metrics": ("MoveMetrics", "ReplayMetrics", "move_metrics"),
    "workflows": ("MoveComparison", "PlanRun", "ResidualLimitedTimes", "anti_windup_vector", "compare_move",
        "default_spec", "design_model", "payload_error", "plan_and_replay", "plan_nonlinear_and_replay",
        "replay_moves", "replay_runs", "residual_limited_times", "verification_model", "verify_move"),
    "nl_planner": ("NonlinearPlan", "PlanningModel", "plan_nonlinear", "planning_model"),
    "certify": ("ArmCheck", "Certificate", "certify"),
    "robust": ("PayloadStep", "Schedule", "certify_design", "certify_schedule", "observer_handover", "payload_step", "robust_lqg",
        "scheduled_controller"),
    "tvlqr": ("KalmanSequence", "LQRSequence", "TrackingLQG", "TrajectoryModel", "finite_horizon_lqr", "tracking_lqg",
        "tv_kalman"),
    "measurements": ("Measurements", "read_measurements"),
    "identify": ("Identification", "ModalEstimate", "ModeFit", "era_modes", "fit_modes", "identify"),
    "truncation": ("TruncationStudy", "truncation_study"),
    "sweep": ("SWEEP_KEYS", "SweepResult", "SweepSetup", "Vary", "grid_samples", "make_setup", "monte_carlo_samples",
        "parse_vary", "run_sweep", "wilson_interval"),
    "plots": ("plot_bode", "plot_mode_shapes", "plot_move_comparison", "plot_paper_figures",
        "plot_plan_replays", "plot_certificate", "plot_identification", "plot_pzmap", "plot_sensitivity", "plot_sweep", "plot_truncation_study"),
    "plant": ("PLANT_OUTPUTS", "PLANT_UNITS", "full_plant", "plant", "plant_matrices",
        "static_flexibility", "transmission_zeros"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'flexctrl' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})


class _Package(types.ModuleType):
    """Keeps a re-export whose name is also a submodule's (``plant``) the function, not the module.

    Importing ``flexctrl.plant`` sets the package attribute ``plant`` to the
    submodule; an eager ``from .plant import plant`` used to overwrite it.
    """

    def __setattr__(self, name: str, value) -> None:
        if isinstance(value, types.ModuleType) and value.__name__ == f"{__name__}.{name}" and name in _MODULE_OF:
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package

