# Baseline: centralised-critic MADDPG (Lowe et al. 2017), Gumbel-softmax actors.
algo: maddpg-central
