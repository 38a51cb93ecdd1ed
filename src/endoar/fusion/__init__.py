"""Fusion (thesis chapter 3): learning the FBG -> tip-pose map online and fusing it with visual SLAM.

`endoar.fusion.elm` holds the extreme learning machine with RBF nodes and its online sequential update with a
forgetting factor (eqs. 3.1-3.17). Nothing is imported here, so `import endoar.fusion` stays light.
"""
