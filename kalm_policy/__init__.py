"""kalm_policy: trajectory policies behind one seam (base.py), chosen by name (registry.py).

dataset.py (demos -> keypoint-frame samples, pure numpy), base.py (the policy interface, candidates, checkpoint
files), registry.py (policies by name, `load_policy`), diffuser.py (the keypoint-conditioned Diffuser: model.py
1-D temporal UNet, diffusion.py normaliser / schedulers / loss / sampling, train.py training + outputs),
replay.py (the no-learning floor), skill.py (skill directory layout), node.py (ROS 2 service).
"""

__version__ = "0.1.0"
