"""The typed settings: one pydantic model per configuration section, checked once at load.

:func:`avo_core.config.load_config` merges the shipped YAML files, a ``--params`` file and
overrides into one nested dict, then validates it against :class:`Settings`; a value of the wrong
kind, out of range or null where the code cannot take null is refused there, naming the file it
came from and the dotted key. Code below the loaders may take the typed view
(:func:`avo_core.config.load_settings`, or :func:`avo_core.config.section` for one section of a
dict it was given) instead of reading and converting the dict itself.

Each field's type says its kind and range (:mod:`avo_core.config.types`); a field that may be
null says what null does. The models forbid keys they do not know, so the YAML files and the
schema cannot drift apart unnoticed (a test loads the shipped defaults).
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from avo_core.config.types import (
    TEXT,
    Refusal,
    choice,
    integer,
    integer_kind,
    integers_list,
    list_kind,
    nullable,
    num,
    number_kind,
    numbers_list,
    one_or_list,
    text,
    text_or_int,
    texts_list,
)
from avo_core.config.types import boolean as _boolean

Number = Annotated[float, num()]
Positive = Annotated[float, num(gt=0)]
NonNegative = Annotated[float, num(ge=0)]
Fraction = Annotated[float, num(ge=0, le=1)]
Count = Annotated[int, integer(ge=1)]
Natural = Annotated[int, integer(ge=0)]
Flag = Annotated[bool, _boolean()]
Name = Annotated[str, text()]
Vec3 = Annotated[list[float], numbers_list(3)]
Quaternion = Annotated[list[float], numbers_list(4)]  # (x, y, z, w)
Joints = Annotated[list[float], numbers_list(16)]  # one per joint, joint_0.0 .. joint_15.0
Rgba = Annotated[list[float], numbers_list(4, ge=0, le=1)]
Names = Annotated[list[str], texts_list(min_len=1, unique=True)]
Threads = Annotated[int, integer(ge=0)]  # torch threads; 0: torch's default (one per core)


def _null_threads() -> Any:
    return nullable(integer_kind(ge=0), "null: commands.torch_threads")


class Section(BaseModel):
    """A mapping of settings: every key known, none missing, the model frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)


# ============================================================================== commands
class Commands(Section):
    torch_threads: Threads
    budget: Name  # one of solver.budgets (checked by Settings)


# ============================================================================== diffusion
class DiffusionMode(Section):
    zeta_dim: Natural
    checkpoint: Annotated[str | None, nullable(TEXT, "null: this mode has no trained model yet")]


class DiffusionModel(Section):
    hidden: Count
    layers: Count
    time_embedding: Annotated[int, integer(ge=2)]


class DiffusionSchedule(Section):
    num_train_timesteps: Count
    beta_schedule: Annotated[str, choice("linear", "scaled_linear", "squaredcos_cap_v2")]
    sampling_steps: Count
    clip_sample_range: Annotated[
        float | None, nullable(number_kind(gt=0), "null: the predicted clean samples are not clipped")
    ]
    timestep_spacing: Annotated[str, choice("leading", "trailing", "linspace")]

    @model_validator(mode="after")
    def _steps(self) -> DiffusionSchedule:
        if self.sampling_steps > self.num_train_timesteps:
            raise Refusal(
                "sampling_steps",
                f"is {self.sampling_steps}, more than num_train_timesteps ({self.num_train_timesteps}); "
                "lower it or train with more timesteps",
            )
        return self


class DiffusionTrain(Section):
    epochs: Count
    batch_size: Count
    lr: Positive
    weight_decay: NonNegative
    val_fraction: Annotated[float, num(ge=0, lt=1)]
    torch_threads: Threads


class ContactCost(Section):
    weight: NonNegative
    subtasks: Annotated[list[str], texts_list(unique=True)]


class Diffusion(Section):
    state_dim: Count
    action_dim: Count
    std_floor: Positive
    rho_successful: Positive
    modes: dict[str, DiffusionMode]
    model: DiffusionModel
    schedule: DiffusionSchedule
    train: DiffusionTrain
    contact_cost: ContactCost


# ============================================================================== hardware
class Can(Section):
    interface: Name  # a python-can interface (socketcan, virtual, pcan, ...)
    channel: Annotated[str | int, text_or_int()]
    bitrate: Annotated[int, integer(gt=0)]
    device_id: Natural


class Driver(Section):
    period_ms: Positive
    servo_on_at_start: Flag
    startup_settle_s: NonNegative
    p_gain: Annotated[list[float], numbers_list(16, ge=0)]
    d_gain: Annotated[list[float], numbers_list(16, ge=0)]
    pwm_per_nm: Positive
    pwm_limit: Annotated[list[float], numbers_list(16, gt=0)]
    velocity_cutoff_hz: Positive
    home: Joints
    home_speed: Positive
    lib_cmd_topic: Name
    info_poll_s: Positive
    temperature_period_ms: Natural
    diagnostics_topic: Name
    diagnostics_rate: Positive
    diagnostics_check_s: Positive
    gc_freeze: Flag
    gc_collect_period_s: Positive
    stall_dump_ms: NonNegative  # 0: off
    loop_process: Flag
    switch_interval_ms: NonNegative  # 0: Python's default
    nice: Annotated[int, integer(ge=-20, le=19)]
    rt_priority: Annotated[int, integer(ge=0, le=99)]  # 0: normal scheduling


class HandCommand(Section):
    max_step: Positive
    out_of_range: Annotated[str, choice("clip", "refuse")]
    watchdog_timeout: Positive


StatusAction = Annotated[str, choice("servo_off", "warn", "report")]


class Fault(Section):
    silent_ms: Positive
    on_silent: Annotated[str, choice("servo_off", "hold")]
    status: dict[str, StatusAction]
    servo_state_grace_s: Positive
    temperature_warn_c: Number
    temperature_off_c: Number
    temperature_valid_c: Annotated[list[float], numbers_list(2)]
    stall_time: Positive
    stall_velocity: NonNegative
    on_stall: Annotated[str, choice("relax", "servo_off")]
    relax_fraction: Annotated[float, num(ge=0, lt=1)]
    late_ms: NonNegative

    @model_validator(mode="after")
    def _temperatures(self) -> Fault:
        low, high = self.temperature_valid_c
        if not low < high:
            raise Refusal("temperature_valid_c", f"must be [low, high] with low < high; got {[low, high]}")
        if not self.temperature_warn_c <= self.temperature_off_c:
            raise Refusal(
                "temperature_warn_c",
                f"({self.temperature_warn_c:g}) must be <= temperature_off_c ({self.temperature_off_c:g})",
            )
        return self


class Emulator(Section):
    inertia: Positive
    damping: NonNegative
    substep_ms: Positive
    stop_margin: NonNegative
    initial: Annotated[
        list[float] | None, nullable(list_kind(number_kind(), 16), "null: start at hardware.driver.home")
    ]
    hardware_version: Natural
    firmware_version: Natural
    status_flags: Annotated[int, integer(ge=0, le=255)]
    serial: Name
    temperature_c: Annotated[float | list[float], one_or_list(number_kind(), 16)]
    palm_temperature_c: Annotated[int, integer()]
    channel: Name


class Wonik(Section):
    joint_prefix: str
    state_topic: Name
    command_topic: Name
    controller_joints: Annotated[
        list[str] | None,
        nullable(list_kind(TEXT, 16, unique=True), "null: the controller's standard order"),
    ]


class Vicon(Section):
    source: Annotated[str, choice("transform", "pose")]
    source_topic: Name
    frame_id: Name
    child_frame_id: Name
    mocap_to_world_xyz: Vec3
    mocap_to_world_quat: Quaternion
    quat_norm_tolerance: Positive
    stamp: Annotated[str, choice("source", "receive")]
    stamp_max_age: Positive
    stamp_max_future: NonNegative
    jump_distance: Positive
    jump_angle: Positive
    stale_age: Positive
    diagnostics_topic: Name
    diagnostics_rate: Positive
    emulator_rate: Positive


class Hardware(Section):
    bridge: Name  # a key of ros.launcher.bridges (checked by Settings)
    emulate: Flag
    can: Can
    driver: Driver
    command: HandCommand
    fault: Fault
    emulator: Emulator
    wonik: Wonik
    vicon: Vicon


# ============================================================================== ros
class Network(Section):
    domain_id: Annotated[int, integer(ge=0, le=232)]
    discovery_range: Annotated[str, choice("LOCALHOST", "SUBNET", "OFF", "SYSTEM_DEFAULT")]
    shared_memory: Flag


class Qos(Section):
    sensor_depth: Count
    state_depth: Count
    command_depth: Count
    plan_depth: Count
    contact_mode_depth: Count
    events_depth: Count
    planner_events_depth: Count


class Estimator(Section):
    max_joint_age_s: Positive
    max_mocap_age_s: Positive
    quat_norm_tolerance: Positive
    mocap_to_world_quat: Quaternion
    marker_to_object_quat: Quaternion
    watchdog_period_s: Positive
    publish_rate_hz: Positive


class Sequencer(Section):
    invalid_grace_s: NonNegative
    abort_on_drop: Flag
    check_period_s: Positive
    start_requires_state_within_s: Positive
    rehold_window_s: NonNegative
    planner_stall_s: Positive


class RosPlanner(Section):
    method: Name
    budget: Annotated[str | None, nullable(TEXT, "null: commands.budget")]
    seed: Natural
    value_source: Annotated[str, choice("service", "local")]
    action_duration_s: Annotated[float | None, nullable(number_kind(gt=0), "null: sim.action_duration")]
    max_state_age_s: Positive
    stall_timeout_s: Positive
    device: Name
    torch_threads: Annotated[int | None, _null_threads()]


class ValueServer(Section):
    torch_threads: Annotated[int | None, _null_threads()]


class RosNode(Section):
    spin_timeout_s: Positive
    executor: Annotated[str, choice("events", "single_threaded")]
    teardown_timeout_s: Annotated[float, num(ge=0.5)]


class Demo(Section):
    startup_timeout_s: Positive
    task_timeout_s: Positive


ExitPolicy = Annotated[str, choice("restart", "stop_all")]


class LaunchTarget(Section):
    use_sim_time: Flag
    hardware_bridges: Flag
    nodes: Names


class Launcher(Section):
    sigint_timeout_s: Positive
    sigterm_timeout_s: Positive
    poll_period_s: Positive
    on_exit: dict[str, ExitPolicy]
    default_on_exit: ExitPolicy
    restart_limit: Natural
    restart_window_s: Positive
    restart_delay_s: NonNegative
    bridges: dict[str, Names]
    targets: dict[str, LaunchTarget]


class Tools(Section):
    discovery_timeout_s: Positive
    list_settle_s: NonNegative
    hz_window_s: Positive
    task_service_timeout_s: Positive
    task_status_settle_s: NonNegative
    task_status_events: Count
    teardown_timeout_s: Annotated[float, num(ge=0.5)]


class FaultRow(Section):
    name: Name
    fault: Annotated[str, choice("kill", "stream", "starve", "signal")]
    target: Name
    duration_s: NonNegative
    expect: Annotated[str, choice("finished", "aborted", "stopped")]


class Faults(Section):
    method: Name
    inject_after_steps: Natural
    seed: Natural
    startup_timeout_s: Positive
    row_timeout_s: Positive
    hold_window_s: NonNegative
    rows: list[FaultRow]
    hardware_rows: list[FaultRow]
    emulator_fault_service: Name
    emulator_max_fault_s: Positive


class ViewColors(Section):
    best_path: Rgba
    particle_path: Rgba
    cap_path: Rgba
    force: Rgba
    in_contact: Rgba
    regrasp: Rgba
    caption: Rgba
    screwdriver_shaft: Rgba
    screwdriver_handle: Rgba
    screwdriver_cap: Rgba


class View(Section):
    host: Name
    port: Annotated[int, integer(ge=0, le=65535)]  # 0: a free port
    rate_hz: Positive
    force_scale_m_per_n: Positive
    arrow_shaft_diameter_m: Positive
    arrow_head_diameter_m: Positive
    path_width_m: Positive
    particle_width_m: Positive
    contact_marker_scale: Positive
    caption_height_m: Positive
    colors: ViewColors


class Ros(Section):
    use_sim_time: Flag
    network: Network
    topics: dict[str, Name]
    services: dict[str, Name]
    qos: Qos
    estimator: Estimator
    sequencer: Sequencer
    planner: RosPlanner
    value_server: ValueServer
    node: RosNode
    demo: Demo
    launcher: Launcher
    tools: Tools
    faults: Faults
    view: View


# ============================================================================== runner
class Pregrasp(Section):
    press_force: NonNegative
    fingers: Names


class SeedRange(Section):
    first: Natural
    count: Natural


class Protocol(Section):
    final_seeds: SeedRange
    tuning_seed_min: Natural


DeadlinePolicy = Annotated[str, choice("anytime", "hold")]


class RunnerPlanner(Section):
    pipeline: Flag
    tolerance_joint_rad: NonNegative
    tolerance_object_rad: NonNegative
    correction_iterations: Natural
    deadline: DeadlinePolicy
    first_solve_deadline: DeadlinePolicy


class Runner(Section):
    pregrasp: Pregrasp
    protocol: Protocol
    planner: RunnerPlanner


# ============================================================================== scene
class Links(Section):
    cross_section: Annotated[list[float], numbers_list(2, gt=0)]
    distal_length: Positive
    thumb_distal_length: Positive


class Hand(Section):
    base_pos: Vec3
    base_quat: Quaternion
    kp: Positive
    fingertip_radius: Positive
    links: Links
    ring_hold: Annotated[list[float], numbers_list(4)]
    nominal_grasp: Joints


class Screwdriver(Section):
    pivot_pos: Vec3
    shaft_radius: Positive
    shaft_length: Positive
    shaft_mass: Positive
    handle_radius: Positive
    handle_length: Positive
    handle_mass: Positive
    cap_radius: Positive
    cap_thickness: Positive
    cap_mass: Positive
    tilt_joint_limit: Positive
    damping_roll_pitch: NonNegative
    damping_yaw: NonNegative


class Friction(Section):
    fingertip_object: Positive
    link_object: NonNegative


class Scene(Section):
    hand: Hand
    screwdriver: Screwdriver
    friction: Friction


# ============================================================================== sim
class Impedance(Section):
    kd: NonNegative
    added_inertia: NonNegative
    gravity_compensation: Flag
    clamp_to_effort_limits: Flag


class SimObject(Section):
    rolling_friction: NonNegative
    spinning_friction: NonNegative


class Reset(Section):
    joint_noise: NonNegative
    tilt_noise: NonNegative
    yaw_range: Annotated[list[float], numbers_list(2)]
    joint_limit_margin: NonNegative
    grasp_fingers: Names
    approach_gap: NonNegative
    press_force: NonNegative
    placement_iterations: Natural
    placement_tolerance: Positive
    approach_time: Positive
    fixture_hold_time: NonNegative
    fixture_max_torque: NonNegative
    settle_time: NonNegative
    max_tilt: NonNegative
    max_tip_distance: NonNegative
    max_object_speed: NonNegative
    min_link_clearance: Number
    max_attempts: Count

    @model_validator(mode="after")
    def _yaw(self) -> Reset:
        low, high = self.yaw_range
        if not low <= high:
            raise Refusal("yaw_range", f"must be [low, high] with low <= high; got {[low, high]}")
        return self


class Drop(Section):
    max_tilt: Positive
    max_fingertip_distance: Positive


class Render(Section):
    width: Count
    height: Count
    fps: Positive
    target: Vec3
    distance: Positive
    yaw: Number
    pitch: Number
    fov: Annotated[float, num(gt=0, lt=180)]
    hold_actions: Natural


class SimVicon(Section):
    parent_frame: Name
    child_frame: Name
    rate: Positive
    position_noise: NonNegative
    rotation_noise: NonNegative
    latency: NonNegative
    dropout: Fraction
    dropout_mode: Annotated[str, choice("skip", "zero")]


class SimCommands(Section):
    limit_tolerance: NonNegative


class SimNode(Section):
    real_time_factor: Positive
    max_lag: Positive
    seed: Natural
    reset_service: Name
    fault_service: Name
    max_fault_s: Positive
    joint_states_rate: Positive
    clock_rate: Positive
    vicon: SimVicon
    commands: SimCommands


class Sim(Section):
    dt: Positive
    gravity: Vec3
    solver_iterations: Count
    action_duration: Positive
    impedance: Impedance
    object: SimObject
    reset: Reset
    drop: Drop
    render: Render
    node: SimNode


# ============================================================================== solver
class Kernel(Section):
    type: Annotated[str, choice("rbf")]
    bandwidth_eps: Positive


class Gamma(Section):
    anneal_above: Natural


class Clip(Section):
    max_norm: Positive
    per: Annotated[str, choice("particle", "knot")]


class LinalgThreads(Section):
    count: Annotated[int, integer(ge=0)]  # 0: torch's thread count
    min_particles: Count


class Fallback(Section):
    factor: Annotated[float, num(gt=1)]
    max_tries: Natural


class Resample(Section):
    temperature: Positive
    noise_std: NonNegative


class Iterations(Section):
    first: Natural
    online: Natural


class Solver(Section):
    step_size: Positive
    alpha_J: NonNegative
    alpha_C: NonNegative
    num_particles: Count
    kernel: Kernel
    gamma: Gamma
    clip: Clip
    freeze_at_bounds: Flag
    slack_clamp: Positive
    regularisation: NonNegative
    linalg_dtype: Annotated[str, choice("float32", "float64")]
    linalg: Annotated[str, choice("dense", "structured")]
    evaluation: Annotated[str, choice("torch", "compiled")]
    check_sparsity: Flag
    linalg_threads: LinalgThreads
    fallback: Fallback
    penalty_weight: NonNegative
    resample: Resample
    seed: Natural
    budgets: dict[str, dict[str, Iterations]]


# ============================================================================== task
class Goal(Section):
    roll: Number = 0.0
    pitch: Number = 0.0
    yaw_offset: Number = 0.0


class Costs(Section):
    scale: NonNegative
    goal_final: NonNegative
    goal_running: NonNegative
    upright: NonNegative
    force: NonNegative
    env_force: NonNegative
    object_delta: NonNegative
    tilt_delta: NonNegative
    dq: NonNegative
    state_to_final: NonNegative


class SubTask(Section):
    name: Name
    mode: Annotated[list[int], integers_list(min_len=1, ge=0, le=1)]
    horizon: Count
    goal: Goal
    costs: dict[str, NonNegative] = Field(default_factory=dict)  # some of task.costs, for this one

    @model_validator(mode="after")
    def _cost_keys(self) -> SubTask:
        unknown = sorted(set(self.costs) - set(Costs.model_fields))
        if unknown:
            raise Refusal(
                "costs", f"names unknown cost terms {unknown}; allowed: {', '.join(Costs.model_fields)}"
            )
        return self


class LinkClearanceSettings(Section):
    enabled: Flag
    distance: NonNegative
    radius: Positive
    samples: list[Annotated[list[float], numbers_list(2, ge=0)]]
    finger_pairs: list[Annotated[list[str], texts_list(min_len=2, unique=True)]]


class TaskConstraints(Section):
    pyramid_sides: Annotated[int, integer(ge=3)]
    pivot_mu_factor: Positive
    min_normal_force: dict[str, NonNegative]
    avoid_contact_distance: NonNegative
    cap_finger: Annotated[str | None, nullable(TEXT, "null: no cap region constraint")]
    cap_region_radius: Positive
    force_bound: Positive
    dq_bound: Positive
    joint_limit_margin: NonNegative
    max_object_step: Annotated[float | None, nullable(number_kind(gt=0), "null: no limit")]
    link_clearance: LinkClearanceSettings
    gravity: NonNegative


class TaskInit(Section):
    dq_std: NonNegative
    force_std: NonNegative
    force_scale: dict[str, NonNegative]


class Task(Section):
    name: Name
    fingers: Names
    sequence: Annotated[list[SubTask], Field(min_length=1)]
    constraints: TaskConstraints
    init: TaskInit
    costs: Costs

    @model_validator(mode="after")
    def _modes(self) -> Task:
        for k, sub in enumerate(self.sequence):
            if len(sub.mode) != len(self.fingers):
                raise Refusal(
                    f"sequence[{k}].mode",
                    f"must have one bit per finger of task.fingers ({', '.join(self.fingers)}); "
                    f"got {sub.mode}",
                )
        return self


# ============================================================================== value
class ValueMode(Section):
    hidden: Count
    zeta_dim: Natural
    alpha: NonNegative
    beta: NonNegative
    checkpoint: Annotated[str | None, nullable(TEXT, "null: no trained ensemble; T.O. only for this mode")]


class PregraspCheck(Section):
    max_tip_distance: Positive
    max_tilt: Positive


class Execution(Section):
    ray_num_cpus: Positive
    ray_max_retries: Natural
    max_failed_shards: Natural


class Collect(Section):
    budget: Name  # one of solver.budgets (checked by Settings)
    batch: Count
    store_plans: Flag
    plan_resolution: Positive
    torch_threads: Threads
    pregrasp_check: PregraspCheck
    execution: Execution


class ValueTrain(Section):
    lr: Positive
    batch_size: Count
    epochs: Count
    val_fraction: Annotated[float, num(ge=0, lt=1)]
    torch_threads: Threads
    require_pregrasp_ok: Flag
    holdout_seeds: SeedRange


class SingleVf(Section):
    member: Natural
    beta: NonNegative


class Value(Section):
    num_members: Count
    state_dim: Count
    std_floor: Positive
    rho_max: Positive
    modes: dict[str, ValueMode]
    collect: Collect
    train: ValueTrain
    single_vf: SingleVf
    service_timeout_s: Positive

    @model_validator(mode="after")
    def _member(self) -> Value:
        if self.single_vf.member >= self.num_members:
            raise Refusal(
                "single_vf.member",
                f"is {self.single_vf.member}, but the ensembles have num_members = {self.num_members} "
                f"(members 0..{self.num_members - 1})",
            )
        return self


# ============================================================================== the whole
SECTIONS: dict[str, type[Section]] = {
    "commands": Commands,
    "diffusion": Diffusion,
    "hardware": Hardware,
    "ros": Ros,
    "runner": Runner,
    "scene": Scene,
    "sim": Sim,
    "solver": Solver,
    "task": Task,
    "value": Value,
}


class Settings(Section):
    """Every section, typed: ``settings.sim.dt``."""

    commands: Commands
    diffusion: Diffusion
    hardware: Hardware
    ros: Ros
    runner: Runner
    scene: Scene
    sim: Sim
    solver: Solver
    task: Task
    value: Value

    @model_validator(mode="after")
    def _across(self) -> Settings:
        budgets = sorted(self.solver.budgets)
        for key, budget in (
            ("commands.budget", self.commands.budget),
            ("ros.planner.budget", self.ros.planner.budget),
            ("value.collect.budget", self.value.collect.budget),
        ):
            if budget is not None and budget not in self.solver.budgets:
                raise Refusal(key, f"is '{budget}', not a budget of solver.budgets ({', '.join(budgets)})")
        bridges = sorted(b for b in self.ros.launcher.bridges if b != "emulate")
        if self.hardware.bridge not in bridges:
            raise Refusal(
                "hardware.bridge",
                f"is '{self.hardware.bridge}'; use one of {', '.join(bridges)} (ros.launcher.bridges)",
            )
        return self


__all__ = ["SECTIONS", "Refusal", "Section", "Settings", *(m.__name__ for m in SECTIONS.values())]
