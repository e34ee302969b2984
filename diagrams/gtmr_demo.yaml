# Scenarios of the open-loop GTMR demo (handover/apps/gtmr_demo.py, GtmrDemoScenario).
# `make demo` runs gtmr_quadrotor. Units: m, s, deg.

gtmr_quadrotor: &base
  # The paper's collinear quadrotor with its 0.25 kg tool (models/robots/quadrotor.yaml).
  robot: {name: quadrotor}
  p_WB_start: [0.0, 0.0, 1.5]
  heading_start_deg: 0.0
  hover_time: 1.0
  leg_time: 2.0               # accelerate and brake
  turn_time: 2.5             # turn round on the spot
  tilt_max_deg: 12.0          # pitch during a leg
  turn_deg: 180.0             # so the second leg flies back to the start
  duration: null              # the whole manoeuvre, 11 s
  sample_time: 0.002
  frames_per_second: 30.0

gtmr_hexarotor:
  <<: *base
  # The tilted, fully actuated hexarotor (models/robots/hexarotor.yaml).
  robot: {name: hexarotor}
  heading_start_deg: 30.0
