"""crackess.prompt"""
