"""crackess.refine"""
