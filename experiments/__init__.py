"""Scripts and example plants that reproduce and extend the paper's simulations."""
