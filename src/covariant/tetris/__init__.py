"""Tetris with a compiled bitboard simulator, the classic feature sets and natural policy gradient on it."""
