"""vertip.core"""
