# Study Table 1: expectation belief, cooperation fee 0.6.
belief: expectation
fee: 0.6
