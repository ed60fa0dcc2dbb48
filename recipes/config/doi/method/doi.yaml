# @package _global_
# DOI (the default): |Z| skills within the KL budget ε of the expert occupancy.
method: doi
