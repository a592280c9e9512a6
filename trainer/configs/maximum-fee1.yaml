# Study Table 2: maximum belief, cooperation fee 1.
belief: maximum
fee: 1.0
