"""Study logic behind the routes: studies, participants, assignment, game sessions, images."""
