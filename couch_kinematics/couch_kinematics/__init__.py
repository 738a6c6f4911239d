"""Kinematics of the three couch designs of the seed papers. Pure numpy/scipy, no ROS."""
