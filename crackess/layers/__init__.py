"""crackess.layers"""
