# The randomization of `handover campaign` (handover/apps/campaign/randomize.py,
# CampaignConfig).
# Every episode seed draws, from these ranges, the robot's start, the person's body
# and walk, the object's mass and (randomize_noise_seed) the sensor noise seed;
# the families' parameters shape the robustness episodes (--family NAME).
#   handover campaign --scenario_file diagrams/paper.yaml --campaign_file diagrams/campaign.yaml
campaign:
  robot_start:
    # anywhere behind the person (IV-B): 3 to 6 m, bearing 135-225 deg in F_Ht,
    # height of O_B from the shoulder line
    distance: [3.0, 6.0]
    bearing_deg: [135.0, 225.0]
    height: [-0.4, 0.4]
  human_motion:
    initial_yaw_deg: [-180.0, 180.0]
    waypoints: [0, 3]          # walks, each: wait, turn to face, walk, turn back
    step_distance: [0.5, 2.0]  # m
    area_radius: 2.5           # m around the start
    speed: [0.3, 1.2]          # m/s, human walking speeds
    wait: [1.0, 6.0]           # s
    turn_rate: [0.5, 1.5]      # rad/s
    final_yaw_deg: [-60.0, 60.0]  # relative to the initial yaw
  human_height_m: [1.60, 1.90]
  human_mass_kg: [55.0, 95.0]
  object_mass_kg: [0.15, 0.35]
  randomize_noise_seed: true
  families:
    noise_scale: 3.0
    walk_into_delay: [0.5, 4.0]
    walk_into_speed: [0.8, 1.4]
    walk_into_overshoot: 1.0
    turn_away_time: [2.0, 8.0]
    turn_away_angle_deg: [90.0, 180.0]
    turn_away_rate: [0.8, 1.5]
    walk_off_delay: [2.0, 10.0]
    walk_off_distance: [6.0, 10.0]
    walk_off_speed: [1.0, 1.5]
    walk_off_spread_deg: 60.0
    # leave_after_grasp: once they hold the object the person walks off, in a
    # direction from their forward axis then (0: at the robot, 180: away)
    leave_delay: [0.0, 1.0]       # s
    leave_heading_deg: [0.0, 180.0]  # either way
    leave_distance: [2.0, 5.0]    # m
    leave_speed: [0.6, 1.3]       # m/s
    leave_turn_probability: 0.5   # else they step off without turning
    # walk_approach: the person keeps walking and turning while the robot
    # approaches (IV-C, Fig. 4); the paper's walks are 0.5 m/s
    walk_approach:
      waypoints: [2, 4]
      step_distance: [1.0, 2.0]
      area_radius: 2.5
      speed: [0.3, 0.6]
      wait: [0.0, 1.5]
      turn_rate: [0.8, 1.5]
      final_yaw_deg: [-60.0, 60.0]
    # marker_dropouts: bursts of lost frames and of lost markers (faults.FaultBursts)
    frame_loss: {rate_hz: 0.2, duration_s: [0.1, 0.5], probability: 0.8}
    marker_loss: {rate_hz: 0.3, duration_s: [0.2, 1.0], probability: 0.5}
    # solver_failures: bursts of failed NMPC solves; longer than
    # nmpc.max_failures (5) periods of 10 ms, the robot hovers, then cold-starts
    solver_failures: {rate_hz: 0.2, duration_s: [0.02, 0.1], probability: 1.0}
