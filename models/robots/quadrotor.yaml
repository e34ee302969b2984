# The paper's collinear quadrotor (Sec. IV-B). Geometry, mass and inertia live in the SDF
# (the one source of the rotor layout); here is what an SDF cannot say.
# Numbers are assumed, typical of a 0.5 m-class quadrotor with 10-inch propellers; the
# paper gives none. Rotor i is the SDF's frame rotor_i.
name: quadrotor
model: package://handover/robots/quadrotor.sdf
# +1: propeller turns clockwise seen from above, its reaction moment on the body is along
# +thrust axis (see gtmr_model.allocation_matrices). Diagonal rotors spin alike.
spin: [1, -1, 1, -1]
# Drag moment / thrust [m], c_tau / c_f; 0.01-0.02 m is typical of 9-10 inch propellers.
drag_to_thrust: [0.016, 0.016, 0.016, 0.016]
# Thrust bounds [N], (20a): idle thrust 0.2 N; 8 N max (thrust-to-weight ~2.2 with the tool).
gamma_min: [0.2, 0.2, 0.2, 0.2]
gamma_max: [8.0, 8.0, 8.0, 8.0]
# Thrust-rate bounds [N/s], (20b): ~0.13 s from idle to full thrust.
gamma_dot_min: [-60.0, -60.0, -60.0, -60.0]
gamma_dot_max: [60.0, 60.0, 60.0, 60.0]
# The carried tool [kg]: 250 g, Sec. IV-B.
object_mass: 0.25
