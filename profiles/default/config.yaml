# Snakemake's workflow profile (read for every run of this Snakefile, before --profile's; override
# with --workflow-profile none). Measured on the 40-scan demo build on 2 cores: the default ILP
# scheduler (one pulp/CBC solve per scheduling round) took 1320 s wall / 2500 s CPU, greedy
# 1064 s / 2044 s (reports/bench/resources.md); the schedule does not change any result.
scheduler: greedy
# one bad scan fails alone (its record says why) while the rest of the dataset builds
keep-going: true
