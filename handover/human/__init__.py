"""The person (Sec. II-C, III-C): the arm and its joint torques (12)–(18)
(`arm`), the body and its ArUco markers (`body`), the walker (4)–(5) and its
inputs (`walker`), its Meshcat and camera geometry (`visual`), and the
person taking the object (`transfer`)."""
