"""What the robot sees of the person (Sec. II-B, IV-B): the onboard camera
(`camera`), the ArUco estimator on its images (`aruco`) and the person's
Kalman filter (`human_filter`)."""
