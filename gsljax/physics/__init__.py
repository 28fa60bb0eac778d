"""The physics the robot's model and its simulated worlds share: world units (:mod:`.world`), the banded
advection-diffusion forward model (:mod:`.forward`) and the paper's scenarios (:mod:`.scenario`)."""
