"""The person (Sec. II-C, III-C): the arm, its IK and joint torques (6),
(12)–(14) (`arm`), the ergonomic outputs built on them (15)–(18) (`ergonomics`),
the body and its ArUco markers (`body`), the walker (4)–(5) (`walker`) and
its inputs, scripted (`script`) or live from the Meshcat page (`live_input`),
its Meshcat and camera geometry (`visual`), and the person taking the object
(`transfer`)."""
