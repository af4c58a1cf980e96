"""The questionnaire after the last game: its questions (fixed wording and answer options, each
turned on in the study file as optional or required) and the checking of a submitted form."""

from __future__ import annotations

from dataclasses import dataclass

from app.studies import QUESTION_IDS, QuestionnaireSection

MAX_TEXT = 2000
FREQUENCY = ("Never", "Less than once a month", "Monthly", "Weekly", "Daily")


@dataclass(frozen=True)
class Question:
    id: str
    text: str
    choices: tuple[str, ...] | None        # None: free text


QUESTIONS: dict[str, Question] = {q.id: q for q in (
    Question("age", "Your age",
             ("18–24", "25–34", "35–44", "45–54", "55–64", "65 or over", "Prefer not to say")),
    Question("gender", "Your gender", ("Woman", "Man", "Non-binary", "Another gender", "Prefer not to say")),
    Question("maps", "How often do you use maps (on paper, a phone or a computer)?", FREQUENCY),
    Question("aerial", "How familiar are you with aerial or satellite images (such as a maps app's satellite view)?",
             ("Not at all", "A little", "Fairly", "Very", "I work with them")),
    Question("games", "How often do you play video or computer games?", FREQUENCY),
    Question("comments", "Anything you would like to tell us about the games?", None),
)}
assert tuple(QUESTIONS) == QUESTION_IDS


def asked(section: QuestionnaireSection) -> list[tuple[Question, bool]]:
    """The questions the study asks, in order, each with whether it must be answered."""
    return [(QUESTIONS[q], getattr(section, q) == "required") for q in QUESTION_IDS if getattr(section, q) != "off"]


def parse(section: QuestionnaireSection, form: dict[str, str | None]) -> tuple[dict[str, str | None], dict[str, str]]:
    """(answers: question id -> answer or None for no answer, problems: question id -> what is wrong)."""
    answers: dict[str, str | None] = {}
    problems: dict[str, str] = {}
    for q, required in asked(section):
        v = (form.get(q.id) or "").strip()
        if q.choices is not None and v and v not in q.choices:
            problems[q.id] = "Please choose one of the answers."
            v = ""
        if q.choices is None and len(v) > MAX_TEXT:
            problems[q.id] = f"Please keep this under {MAX_TEXT} characters."
        if required and not v and q.id not in problems:
            problems[q.id] = "Please answer this question."
        answers[q.id] = v or None
    return answers, problems
