# Baseline: independent DDPG (no partner network; critic Q(o, a_self)).
algo: iddpg
