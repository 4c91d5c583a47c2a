"""The functional core: plain numpy/scipy modules that never import ROS."""
