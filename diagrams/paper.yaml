# Scenarios of the paper's validation (Sec. IV) and variants.
# Load one with `handover run --scenario_file diagrams/paper.yaml --scenario_name NAME`.
# Every field not written here has the default of its dataclass (handover/sim/scenarios.py):
# the paper's figures where the paper gives them.

# The paper's run (IV-B, IV-C, IV-D): the collinear quadrotor with a 0.25 kg tool,
# starting at a random place behind the person (from random_seed); the person makes
# the two displacements of Fig. 4 during the approach; then reach, wait, transfer
# (the person takes the tool) and retreat.
paper: &paper
  random_seed: 1
  duration: 80.0
  robot:
    name: quadrotor
    object_mass: 0.25
  human_motion:
    initial_position: [0.0, 0.0]
    initial_yaw: 0.0
    turn_rate: 1.0
    # The walks' and turns' speeds ramp (HumanScript.walk_accel): a trunk
    # reaches walking speed in about 0.6-1 s from standing (gait initiation,
    # Jian, Winter et al. 1993). null steps them, as a joystick's command would.
    walk_accel: 1.5  # m/s²
    turn_accel: 4.0  # rad/s²
    waypoints:
      # The red star of Fig. 4, then the red triangle; each time the person
      # turns to walk, then turns back to face where they faced.
      - {position: [1.5, 0.5], speed: 0.5, wait: 6.0, final_yaw: 0.0}
      - {position: [0.5, 1.5], speed: 0.5, wait: 6.0, final_yaw: 0.0}

# Fig. 4's orange run: the same, with u_h = 0 in the NMPC (no prediction).
paper_no_prediction:
  <<: *paper
  predict_human_motion: false

# The paper's run with the true person in place of the camera's estimate.
# No perception worker takes the second core, so the NMPC's "auto" placement
# runs the RTI split as MATMPC and acados run it: its preparation in a worker
# process during each control period, its feedback at the sample
# (nmpc.rti_preparation, nmpc.solver_process).
paper_true_person:
  <<: *paper
  estimation: {human: ground_truth}

# The same task with the tilted (fully actuated) hexarotor.
hexarotor:
  <<: *paper
  robot:
    name: hexarotor
    object_mass: 0.25

# Only the approach (IV-C): the run ends when REACH begins.
approach_only:
  <<: *paper
  stop_at_phase: REACH

# Only the reach and the handover (IV-D): the robot starts in front of a
# standing person, at the approach point.
reach_only:
  <<: *paper
  duration: 40.0
  robot_start:
    p_HtB: [1.3, 0.0, -0.3]
  human_motion:
    initial_position: [0.0, 0.0]
    initial_yaw: 0.0
