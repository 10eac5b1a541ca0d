"""crackess.data"""
