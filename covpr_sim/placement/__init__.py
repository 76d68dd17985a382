"""Where robots stand: database poses, query groups (ego + collaborators), and who sees whom."""
