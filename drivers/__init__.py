"""vertip.drivers"""
