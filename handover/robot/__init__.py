"""The multi-rotor (Sec. II-A): its dynamics (1)–(3) with rotor dynamics
(`model`), the plant system (`plant`), robot configurations and their SDF
models (`config`), the mocap, IMU and rotor sensors (`sensors`) and the
robot's state estimator (`estimator`)."""
