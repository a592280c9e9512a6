# Study Table 2: maximum belief, no cooperation fee (the study's most cooperative setup).
belief: maximum
fee: 0.0
