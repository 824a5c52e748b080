"""vertip.recordings"""
