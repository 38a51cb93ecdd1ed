"""Monocular visual odometry (thesis section 3.2.3's camera pose z_c and re-projection error e_s).

`endoar.slam.vo` holds the streaming odometry (`VisualOdometry`, `run_vo`, `VOFrame`), `frontend` the KLT /
Shi-Tomasi / ORB front end, `map` the keyframes and points, `bundle` the windowed bundle adjustment, and
`evaluate` the Sim(3) alignment (eq. 3.19) and trajectory errors. Nothing is imported here, so
`import endoar.slam` stays light.
"""
