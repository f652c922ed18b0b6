"""Predictive-sampling controller on the true simulator state (privileged): evaluation baseline, viewer
controller and teacher."""
