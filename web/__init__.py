"""vertip.web"""
