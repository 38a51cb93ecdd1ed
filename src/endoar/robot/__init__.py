"""The soft continuum robot of thesis chapter 3: constant-curvature kinematics with model mismatch
(`continuum`) and the helically wound FBG fibre with the strain its gratings feel (`fiber`)."""
