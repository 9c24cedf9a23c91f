# Franka Emika Panda, kinematic model from example-robot-data 6.0.0 (panda_description,
# Apache-2.0: LICENSE beside this file). Meshes are not shipped: kinematics do not need them.
robot: panda
urdf: robots/panda/panda.urdf          # relative to conf/
ee_frame: panda_hand_tcp               # tool centre point between the fingertips
base_frame: panda_link0
arm_joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
finger_joints: [panda_finger_joint1, panda_finger_joint2]   # each = gripper_width / 2
gripper:
  max_width: 0.08                      # m
home: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
