"""ManiSkill 3 integration: environments with CPU rendering, motion-planned demonstrations written as episode
shards, closed-loop rollouts (also in parallel processes) and their success intervals.

Works with any policy that has ``reset`` and ``act``, never with a LightningModule. May import: core, model, data.
Must never import: train, inference, serving, experiments, cli. ManiSkill is an optional extra
(``pip install -e '.[sim]'``); it is imported inside the functions that need it.
"""
