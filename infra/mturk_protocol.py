"""What goes over the wire to MTurk and back, as pure functions (no network, no storage).

* ``build_question_html`` / ``wrap_html_question``: the HIT a worker sees, a complete
  HTML document (doctype, head, body) with one question per comparison (goal image, a
  left and a right state image, radio buttons left / right / don't know), a hidden
  ``assignmentId`` field and a form posting to MTurk's ``externalSubmit``; every value
  put into the page is HTML-escaped, and the page is wrapped in an ``HTMLQuestion``
  XML document whose size is checked against MTurk's 65,535-byte limit.
* ``parse_question_html``: the inverse, used by simulated workers to find question ids
  and image URLs in a HIT.
* ``parse_answers``: QuestionFormAnswers XML from an assignment into answers, parsed by
  defusedxml (a document type declaration, entity declarations and external references
  are refused; markup-like text inside an element, escaped as MTurk escapes it, is just
  text). It never raises: malformed, truncated, oversized or hostile input gives a
  result whose ``reason`` says what was wrong, and every oddity met on the way (unknown
  question ids, repeated ids, values outside left / right / unknown, oversized fields)
  is listed in ``problems``.
* ``review_assignment``: the paper's filter. Accept a response only if it is complete
  and its control questions have at most 1 wrong and at most 1 "don't know".
"""

from __future__ import annotations

import html
import re
from dataclasses import dataclass, field
from html.parser import HTMLParser
from xml.etree.ElementTree import Element, ParseError

import defusedxml
import defusedxml.ElementTree

ANSWER_VALUES = ("left", "right", "unknown")
QUESTION_XML_LIMIT = 65535
MAX_ANSWER_XML_BYTES = 64 * 1024
MAX_FREE_TEXT_CHARS = 500
MAX_FEEDBACK_CHARS = 1024
SUBMIT_URLS = {
    "sandbox": "https://workersandbox.mturk.com/mturk/externalSubmit",
    "production": "https://www.mturk.com/mturk/externalSubmit",
}
HTML_QUESTION_NS = "http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/2011-11-11/HTMLQuestion.xsd"
ANSWERS_NS = "http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/2005-10-01/QuestionFormAnswers.xsd"
_QID_RE = re.compile(r"^q\d{2}$")
_CONTROL_CHARS = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


@dataclass(frozen=True)
class QuestionView:
    """One comparison as a worker sees it: an opaque id and three image URLs."""

    qid: str
    goal_url: str
    left_url: str
    right_url: str


# ---- the HIT page ---------------------------------------------------------------------
_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
body {{ font-family: sans-serif; max-width: 900px; margin: auto; }}
fieldset.q {{ margin: 12px 0; border: 1px solid #bbb; }}
fieldset.q img {{ width: 160px; height: 160px; image-rendering: pixelated; }}
.row {{ display: flex; gap: 16px; align-items: flex-end; }}
.row figure {{ margin: 0; text-align: center; }}
</style>
</head>
<body>
<h1>{title}</h1>
<p>{instructions}</p>
<form id="mturk_form" name="mturk_form" method="post" action="{submit_url}">
<input type="hidden" id="assignmentId" name="assignmentId" value="">
{questions}
<p><label for="comment">Comments (optional)</label><br>
<textarea id="comment" name="comment" rows="2" cols="60" maxlength="{max_text}"></textarea></p>
<p><input type="submit" id="submitButton" value="Submit"></p>
</form>
<script>
(function () {{
  var params = new URLSearchParams(window.location.search);
  var id = params.get("assignmentId") || "";
  document.getElementById("assignmentId").value = id;
  if (id === "" || id === "ASSIGNMENT_ID_NOT_AVAILABLE") {{
    document.getElementById("submitButton").disabled = true;
  }}
  var sub = params.get("turkSubmitTo");
  if (sub) {{ document.getElementById("mturk_form").action = sub.replace(/\\/$/, "") + "/mturk/externalSubmit"; }}
}})();
</script>
</body>
</html>
"""

_QUESTION = """<fieldset class="q" data-qid="{qid}">
<legend>Question {number}: which robot position is closer to the goal?</legend>
<div class="row">
<figure><img data-role="goal" src="{goal}" alt="goal"><figcaption>Goal</figcaption></figure>
<figure><img data-role="left" src="{left}" alt="left state"><figcaption>Left</figcaption></figure>
<figure><img data-role="right" src="{right}" alt="right state"><figcaption>Right</figcaption></figure>
</div>
<label><input type="radio" name="{qid}" value="left" required> Left is closer</label>
<label><input type="radio" name="{qid}" value="right"> Right is closer</label>
<label><input type="radio" name="{qid}" value="unknown"> I don't know</label>
</fieldset>"""

DEFAULT_INSTRUCTIONS = (
    "Each question shows a goal position of a robot and two other positions of the same robot. "
    "Pick the position from which the robot would reach the goal sooner, walls included. "
    "If you cannot tell, choose \"I don't know\". Some questions have known answers and are used to check quality."
)


def build_question_html(questions: list[QuestionView], title: str, instructions: str = DEFAULT_INSTRUCTIONS,
                        submit_url: str = SUBMIT_URLS["sandbox"]) -> str:
    """The HIT page: a complete HTML document; every inserted value is escaped."""
    esc = lambda s: html.escape(str(s), quote=True)  # noqa: E731
    blocks = []
    for n, q in enumerate(questions, start=1):
        if not _QID_RE.match(q.qid):
            raise ValueError(f"question id {q.qid!r} is not accepted; use 'q' and two digits, e.g. 'q03'")
        blocks.append(_QUESTION.format(qid=esc(q.qid), number=n, goal=esc(q.goal_url), left=esc(q.left_url),
                                       right=esc(q.right_url)))
    return _PAGE.format(title=esc(title), instructions=esc(instructions), submit_url=esc(submit_url),
                        questions="\n".join(blocks), max_text=MAX_FREE_TEXT_CHARS)


def wrap_html_question(page: str, frame_height: int = 0) -> str:
    """An HTMLQuestion XML document around ``page``; refuses documents over MTurk's limit."""
    cdata = page.replace("]]>", "]]]]><![CDATA[>")
    doc = (f'<HTMLQuestion xmlns="{HTML_QUESTION_NS}"><HTMLContent><![CDATA[\n{cdata}\n]]></HTMLContent>'
           f"<FrameHeight>{int(frame_height)}</FrameHeight></HTMLQuestion>")
    size = len(doc.encode("utf-8"))
    if size > QUESTION_XML_LIMIT:
        raise ValueError(f"the HIT's Question XML is {size} bytes; MTurk accepts at most {QUESTION_XML_LIMIT}: "
                         "put fewer questions in a HIT or shorten the image URLs")
    return doc


class _QuestionPageParser(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.questions: list[dict] = []
        self.form_fields: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "fieldset" and "data-qid" in a:
            self.questions.append({"qid": a["data-qid"]})
        elif tag == "img" and self.questions and a.get("data-role") in ("goal", "left", "right"):
            self.questions[-1][a["data-role"]] = a.get("src", "")
        elif tag in ("input", "textarea") and a.get("name"):
            self.form_fields.append(a["name"])


def parse_xml(text: str) -> Element:
    """An XML document's root, by defusedxml: no DTD (``<!DOCTYPE``), no entity
    declarations, no external references (DefusedXmlException, a ValueError, names
    which); malformed XML raises ParseError."""
    return defusedxml.ElementTree.fromstring(text, forbid_dtd=True)


def parse_question_html(question_xml: str) -> list[QuestionView]:
    """Questions of an HTMLQuestion document (what a worker's browser would show)."""
    root = parse_xml(question_xml)
    content = next((el.text or "" for el in root.iter() if _local(el.tag) == "HTMLContent"), "")
    parser = _QuestionPageParser()
    parser.feed(content)
    return [QuestionView(q["qid"], q.get("goal", ""), q.get("left", ""), q.get("right", "")) for q in parser.questions]


def answers_xml(fields: dict[str, str]) -> str:
    """QuestionFormAnswers XML for form fields, as MTurk builds it from a submitted form."""
    parts = [f'<?xml version="1.0" encoding="UTF-8" standalone="no"?>\n<QuestionFormAnswers xmlns="{ANSWERS_NS}">']
    for name, value in fields.items():
        parts.append(f"<Answer><QuestionIdentifier>{html.escape(name)}</QuestionIdentifier>"
                     f"<FreeText>{html.escape(value)}</FreeText></Answer>")
    parts.append("</QuestionFormAnswers>")
    return "".join(parts)


# ---- answers --------------------------------------------------------------------------
@dataclass(frozen=True)
class ParsedAnswers:
    """An assignment's answers.

    answers: question id -> "left" | "right" | "unknown", for the expected ids with a
        valid value (the first occurrence when an id repeats).
    free_text: other fields (e.g. the comment), control characters removed and cut to
        MAX_FREE_TEXT_CHARS; kept as plain text, never as markup.
    problems: every oddity found; the assignment may still be usable.
    reason: set when nothing could be read (malformed XML, too large, wrong root).
    """

    answers: dict[str, str] = field(default_factory=dict)
    free_text: dict[str, str] = field(default_factory=dict)
    problems: tuple[str, ...] = ()
    reason: str | None = None

    @property
    def readable(self) -> bool:
        return self.reason is None


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


def clean_text(value: str, limit: int = MAX_FREE_TEXT_CHARS) -> str:
    """Plain text safe to store and show: control characters dropped, length capped."""
    return _CONTROL_CHARS.sub("", str(value))[:limit]


def parse_answers(xml_text: object, expected_qids: set[str] | frozenset[str]) -> ParsedAnswers:
    """Answers from QuestionFormAnswers XML; never raises (see ParsedAnswers)."""
    try:
        return _parse_answers(xml_text, frozenset(expected_qids))
    except Exception as exc:  # the last guard: hostile input must not crash a harvest
        return ParsedAnswers(reason=f"answer could not be read ({type(exc).__name__})")


def _parse_answers(xml_text: object, expected: frozenset[str]) -> ParsedAnswers:
    if not isinstance(xml_text, str) or not xml_text.strip():
        return ParsedAnswers(reason="answer is empty")
    size = len(xml_text.encode("utf-8", errors="replace"))
    if size > MAX_ANSWER_XML_BYTES:
        return ParsedAnswers(reason=f"answer XML is {size} bytes, more than the {MAX_ANSWER_XML_BYTES} accepted")
    try:
        root = parse_xml(xml_text)
    except defusedxml.DTDForbidden:
        return ParsedAnswers(reason="answer XML declares a DTD (<!DOCTYPE ...>), which is not accepted: "
                                    "send a QuestionFormAnswers document without one")
    except defusedxml.DefusedXmlException as exc:  # entity declarations, external references
        return ParsedAnswers(reason=f"answer XML declares entities or external references ({type(exc).__name__}), "
                                    "which are not accepted: send a QuestionFormAnswers document without them")
    except ParseError as exc:
        return ParsedAnswers(reason=f"answer XML is malformed or truncated ({clean_text(exc, 120)})")
    if _local(root.tag) != "QuestionFormAnswers":
        return ParsedAnswers(reason=f"answer XML root is {clean_text(_local(root.tag), 60)!r}, not QuestionFormAnswers")
    answers: dict[str, str] = {}
    free: dict[str, str] = {}
    problems: list[str] = []
    for el in root:
        if _local(el.tag) != "Answer":
            problems.append(f"unexpected element {clean_text(_local(el.tag), 60)!r} ignored")
            continue
        qid_el = next((c for c in el if _local(c.tag) == "QuestionIdentifier"), None)
        val_el = next((c for c in el if _local(c.tag) == "FreeText"), None)
        qid = (qid_el.text or "").strip() if qid_el is not None else ""
        value = (val_el.text or "") if val_el is not None else ""
        if not qid:
            problems.append("an answer without a question id was ignored")
            continue
        shown_qid = clean_text(qid, 60)
        if qid in expected:
            if qid in answers:
                problems.append(f"question {shown_qid} answered more than once; the first answer counts")
            elif value.strip() in ANSWER_VALUES:
                answers[qid] = value.strip()
            else:
                problems.append(f"question {shown_qid} has the value {clean_text(value, 40)!r}, "
                                f"not one of {list(ANSWER_VALUES)}")
        elif qid in ("comment", "assignmentId"):
            if len(value) > MAX_FREE_TEXT_CHARS:
                problems.append(f"field {shown_qid} is {len(value)} characters; cut to {MAX_FREE_TEXT_CHARS}")
            free[qid] = clean_text(value)
        else:
            problems.append(f"unknown question id {shown_qid!r} ignored")
    return ParsedAnswers(answers=answers, free_text=free, problems=tuple(problems))


# ---- the quality filter -----------------------------------------------------------------
@dataclass(frozen=True)
class ReviewRules:
    """The paper's acceptance rule.

    max_control_wrong: wrong answers to control questions still accepted (paper: 1).
    max_control_unknown: "don't know" answers to control questions accepted (paper: 1).
    require_complete: every question must carry a valid answer.
    """

    max_control_wrong: int = 1
    max_control_unknown: int = 1
    require_complete: bool = True

    def __post_init__(self) -> None:
        for name in ("max_control_wrong", "max_control_unknown"):
            if getattr(self, name) < 0:
                raise ValueError(f"ReviewRules.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Review:
    """The verdict on one assignment; ``feedback`` is written for the worker."""

    accept: bool
    feedback: str
    answered: int
    missing: int
    control_correct: int
    control_wrong: int
    control_unknown: int


def review_assignment(parsed: ParsedAnswers, questions: list[dict], rules: ReviewRules) -> Review:
    """Apply the filter. ``questions`` are the HIT's manifest entries: dicts with ``qid``,
    ``kind`` ("control" or "target") and, for controls, ``expected`` ("left" or "right")."""
    if not parsed.readable:
        return Review(False, "Your submission could not be read, so it cannot be accepted. "
                      f"({parsed.reason})"[:MAX_FEEDBACK_CHARS], 0, len(questions), 0, 0, 0)
    missing = sum(q["qid"] not in parsed.answers for q in questions)
    controls = [q for q in questions if q["kind"] == "control"]
    given = [parsed.answers.get(q["qid"]) for q in controls]
    correct = sum(a == q["expected"] for a, q in zip(given, controls))
    unknown = sum(a == "unknown" for a in given)
    wrong = sum(a in ("left", "right") and a != q["expected"] for a, q in zip(given, controls))
    answered = len(questions) - missing
    counts = (answered, missing, correct, wrong, unknown)
    if rules.require_complete and missing:
        return Review(False, f"{missing} of the {len(questions)} questions were left unanswered; "
                      "only complete submissions are accepted.", *counts)
    if wrong > rules.max_control_wrong:
        return Review(False, f"{wrong} of the {len(controls)} check questions (whose answer is clear) were answered "
                      f"wrongly; at most {rules.max_control_wrong} is accepted.", *counts)
    if unknown > rules.max_control_unknown:
        return Review(False, f"{unknown} of the {len(controls)} check questions were answered \"I don't know\"; "
                      f"at most {rules.max_control_unknown} is accepted.", *counts)
    return Review(True, "Thank you: your answers passed the quality check.", *counts)
