# The published settings (Korbach et al.): 2000 poses per class, 224 px, the full BasicNet,
# 200 epochs, SAC for 900k steps, 1000 evaluation episodes per object.
# The dataclass defaults are the paper's, so nothing else needs to be written here.
name: paper
