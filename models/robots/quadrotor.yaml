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
# The rotors' limits (20) from a motor model, the paper's ref. [12] (Bicego et al., JIRS
# 2020): thrust gamma = c_f omega^2 with the propeller speed omega bounded (20a), and the
# motor's angular acceleration bounded, so the thrust rate 2 sqrt(c_f gamma) omega_dot is
# bounded by functions of gamma (20b). Numbers assumed, typical of 10-inch propellers.
rotor_model: motor
# c_f [N/(rad/s)^2].
thrust_coefficient: [1.25e-5, 1.25e-5, 1.25e-5, 1.25e-5]
# Idle and full speed [rad/s]: thrust 0.195 N to 8.0 N.
omega_min: [125.0, 125.0, 125.0, 125.0]
omega_max: [800.0, 800.0, 800.0, 800.0]
# Spin-down and spin-up [rad/s^2]: at the mean thrust of a level hover with the tool
# the thrust rate is about +-60 N/s, the constant bound these robots had before.
omega_dot_min: [-4500.0, -4500.0, -4500.0, -4500.0]
omega_dot_max: [4500.0, 4500.0, 4500.0, 4500.0]
# The carried tool [kg]: 250 g, Sec. IV-B.
object_mass: 0.25
