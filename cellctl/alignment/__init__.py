"""Best fit of measured points to design: Kabsch (SVD), the paper's simplex search, minimax, RPS."""
