"""ManiSkill 3 integration: environments with CPU rendering, motion-planned demonstrations.

Works with the ``Policy`` interface, never with a LightningModule. ManiSkill is an optional extra
(``pip install -e '.[sim]'``); it is imported inside the functions that need it.
"""
