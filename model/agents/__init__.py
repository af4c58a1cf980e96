"""Agents behind one interface: start a game, give action probabilities for a state, commit a move."""
