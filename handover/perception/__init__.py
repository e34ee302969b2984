"""What the robot sees of the person (Sec. II-B, IV-B): the onboard camera
(`camera`; `roi_camera` renders only the markers' region), the trunk's
measurement from the markers in a frame (`marker_fit`), the ArUco estimator
system that runs it on the camera's images (`aruco`) and the person's Kalman
filter (`human_filter`)."""
