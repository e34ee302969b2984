# A tilted hexarotor, fully actuated (rank-6 allocation). Geometry, mass and inertia live
# in the SDF (the one source of the rotor layout); here is what an SDF cannot say.
# Numbers are assumed, typical of a ~2 kg, 0.6 m hexarotor with 9-inch propellers.
# Rotor i is the SDF's frame rotor_i.
name: hexarotor
model: package://handover/robots/hexarotor.sdf
# +1: propeller turns clockwise seen from above, its reaction moment on the body is along
# +thrust axis (see gtmr_model.allocation_matrices). Alternating, as the tilts.
spin: [1, -1, 1, -1, 1, -1]
# Drag moment / thrust [m], c_tau / c_f; 0.01-0.02 m is typical of 9-10 inch propellers.
drag_to_thrust: [0.016, 0.016, 0.016, 0.016, 0.016, 0.016]
# Thrust bounds [N], (20a): idle 0.2 N; 10 N max (thrust-to-weight ~2.4 with the tool, tilt included).
gamma_min: [0.2, 0.2, 0.2, 0.2, 0.2, 0.2]
gamma_max: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0]
# Thrust-rate bounds [N/s], (20b): ~0.16 s from idle to full thrust.
gamma_dot_min: [-60.0, -60.0, -60.0, -60.0, -60.0, -60.0]
gamma_dot_max: [60.0, 60.0, 60.0, 60.0, 60.0, 60.0]
# The carried tool [kg]: 250 g, as the paper's Sec. IV-B.
object_mass: 0.25
