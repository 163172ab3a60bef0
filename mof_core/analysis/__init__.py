"""Analysis of recorded runs (router weights over task progress, as the paper's Fig. 4)."""
