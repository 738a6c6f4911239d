"""Offline evaluation of tumour tracking (``couch_track``): the controller's tracking core and
predictors on the simulated couch, without ROS."""
