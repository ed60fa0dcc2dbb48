# @package _global_
# The SMODICE baseline (python recipes/doi.py method=smodice): one policy by weighted BC on the
# expert ratios η_Ẽ, without the DOI stage; the same data, expert ratios, extraction and
# evaluation as DOI.
method: smodice
num_skills: 1
