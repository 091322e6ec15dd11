"""kalm_policy: the keypoint-conditioned Diffuser of KALM.

dataset.py (demos -> keypoint-frame samples, pure numpy), model.py (1-D temporal UNet), diffusion.py (normaliser,
schedulers, loss, sampling), train.py (training + checkpoint), policy.py (run-time sampling, replay floor),
skill.py (skill directory layout), node.py (ROS 2 service), metaworld/ (the Meta-World benchmark worlds).
"""

__version__ = "0.1.0"
