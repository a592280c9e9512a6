# Study Table 1: maximum belief, cooperation fee 0.6.
belief: maximum
fee: 0.6
