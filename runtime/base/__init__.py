"""What every stage uses: cookstate's errors, checked JSON and atomic files, the one-writer folder lock, limits on
arguments, signal handling, and the user cache's place.

May import: the standard library and numpy only; nothing else of cookstate.
"""
