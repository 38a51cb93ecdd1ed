"""Fusion (thesis chapter 3): learning the FBG -> tip-pose map online and fusing it with visual SLAM.

`endoar.fusion.elm` holds the extreme learning machine with RBF nodes and its online sequential update with a
forgetting factor (eqs. 3.1-3.17); `endoar.fusion.physics` a constant-curvature arc prior (shifts and
commanded pressures -> arc -> tip pose) with an ELM on its residual. Nothing is imported here, so
`import endoar.fusion` stays light.
"""
