"""Motion: the Trinity skeleton and its 45 joints (``skeleton``), BVH reading, forward kinematics
and writing (``bvh``, ``bvh_export``), rotation maths (``rotations``), retargeting positions onto
any rig (``retarget``), bone maps (``bonemap``), skeleton geometry of capture (``proportions``)
and the structure checks of rig files (``rig_files``). numpy only; runs inside Blender.
"""
