"""tloc message layer: every message exchanged between the nodes, defined once.

Messages are Protocol Buffers (``protocol/tloc.proto``, package ``tloc.v1``,
schema version :data:`SCHEMA_VERSION`), wrapped in validated frozen
dataclasses (:mod:`protocol.messages`); keys and QoS are in
:mod:`protocol.keys`. MCAP recordings carry the FileDescriptorSet as schema
(encoding "protobuf"), so generic tools decode them without this package.

Topics (``<robot>`` is the robot name, e.g. ``doggy``; rates in sim time)::

    key                       message       publisher        rate
      payload
    tloc/<robot>/clock        Clock         clock master     1 kHz
      tick, sim_time_ns
    tloc/<robot>/state        State         plant            1 kHz
      tick, sim_time_ns, x[12], bat_position[3], bat_velocity[3], impacts
    tloc/<robot>/update_state State         plant            20 Hz (update ticks)
      the State of every optimiser update tick again, for the optimiser
    tloc/<robot>/command      Command       firmware         1 kHz
      tick, torque[3], gain_schedule_id
    tloc/<robot>/gains        GainSchedule  optimiser        20 Hz (every 50 ms)
      id, first_tick, N, gains[N,3,13], forecast[N+1,12], goal_id, timing, ends_at_impact
    tloc/<robot>/goal         Goal          goal             on change
      id, revision, position[3], velocity[3], hit_time_ns, q_p, q_v, q_vib, r_tau, ends_at_impact
    tloc/<robot>/disturbance  Disturbance   scenario/tests   on injection
      torque[3], start_ns, end_ns (None = open)
    tloc/<robot>/throw        Throw         goal (thrower)   per throw, before tick 0
      ball_id, release_time_ns, release_position[3], release_velocity[3], target[3]
    tloc/<robot>/camera       BallObservation plant          20 Hz (update ticks of a ball game)
      tick, sim_time_ns, ball_id (0 = none), position[3] when seen, impacts
    tloc/<robot>/ball         BallEstimate  tracker          one per camera frame
      tick, ball_id, state[6] + covariance[6,6] when tracked, playable, hit_time_ns, hit_position[3],
      hit_velocity[3], effective_mass, reason, goal_id, revision, rest_goal_id, impacts
    tloc/<robot>/impact       Impact        plant            per hit
      ball_id, contact_time_ns, normal[3], impulse, inverse_effective_mass, ball/bat position and velocity
    tloc/<robot>/status/<n>   Status        every node <n>   ~1 Hz and on change
      node, state, counters{str: uint64}, last_error, sim_time_ns

Every message also has ``header``: schema version, message type, sequence
number (per publisher, +1 per message, so gaps reveal loss), robot and
publisher names, and the run id (launch draws one per run; every node drops
messages of other runs; 0 = no run, tools only).

Units::

    tick                      firmware ticks of 1 ms (int, 0 .. MAX_TICK = 3 600 000)
    *_ns                      simulation time in integer nanoseconds (int, 0 .. MAX_RUN_NS = 1 h), never floats
    x = (q, q_dot, theta, theta_dot)   link angles [rad], link rates [rad/s], motor angles [rad], motor rates [rad/s]
    bat_position / position   [m], world frame
    bat_velocity / velocity   [m/s], world frame
    torque                    [N·m]; Command.torque is joint side
    gains[k]                  3×13 on the homogeneous state (x, 1) -> torque [N·m], at tick first_tick + k
    forecast[k]               x* at tick first_tick + k, units of x
    timing                    optimiser wall-clock time [ms]: forecast, linearise, discretise, dp, total
    q_p, q_v, q_vib, r_tau    cost weights (>= 0) on position error, velocity error, vibration, torque
    ids                       >= 1; 0 means "none" (Command.gain_schedule_id, GainSchedule.goal_id)
"""

from . import keys
from .keys import PREFIX, PROTOBUF_TYPES, QOS, TOPIC_MESSAGES, QoS, Topic, all_topics, parse_key, publisher_options
from .messages import (
    BALL_STATE_DIM,
    CARTESIAN_DIM,
    GAIN_COLUMNS,
    MAX_RUN_NS,
    MAX_TICK,
    MESSAGE_ENCODING,
    MESSAGE_TYPES,
    N_JOINTS,
    SCHEMA_ENCODING,
    SCHEMA_VERSION,
    STATE_DIM,
    BallEstimate,
    BallObservation,
    Clock,
    Command,
    Disturbance,
    GainSchedule,
    Goal,
    Header,
    Impact,
    Message,
    NodeState,
    OptimiserTiming,
    ProtocolError,
    State,
    Status,
    Throw,
    header_tail,
    validate_name,
)

__all__ = [
    "BALL_STATE_DIM",
    "BallEstimate",
    "BallObservation",
    "Impact",
    "Throw",
    "CARTESIAN_DIM",
    "GAIN_COLUMNS",
    "MAX_RUN_NS",
    "MAX_TICK",
    "MESSAGE_ENCODING",
    "MESSAGE_TYPES",
    "N_JOINTS",
    "PREFIX",
    "PROTOBUF_TYPES",
    "QOS",
    "SCHEMA_ENCODING",
    "SCHEMA_VERSION",
    "STATE_DIM",
    "TOPIC_MESSAGES",
    "Clock",
    "Command",
    "Disturbance",
    "GainSchedule",
    "Goal",
    "Header",
    "Message",
    "NodeState",
    "OptimiserTiming",
    "ProtocolError",
    "QoS",
    "State",
    "Status",
    "Topic",
    "all_topics",
    "header_tail",
    "keys",
    "parse_key",
    "publisher_options",
    "validate_name",
]
