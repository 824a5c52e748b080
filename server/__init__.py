"""vertip.server"""
