"""crackess.cli"""
