"""crackess.export"""
