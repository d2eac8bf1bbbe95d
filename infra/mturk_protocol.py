"""What goes over the wire to MTurk and back, as pure functions (no network, no storage).

* ``build_question_html`` / ``wrap_html_question``: the HIT a worker sees, a complete
  HTML document (doctype, head, body) with one question per comparison (one composed
  image: goal | left | right, captioned; radio buttons left / right / don't know, all
  required), a progress count ("7 of 12 answered", live), a legend of the marks, two
  questions a row on a wide screen, keyboard answers (left / right arrow, space for
  "don't know", on the focused question; focus then moves to the next unanswered one),
  a hidden ``assignmentId`` field and a form posting to MTurk's ``externalSubmit``;
  every value put into the page is HTML-escaped, and the page is wrapped in an
  ``HTMLQuestion`` XML document whose size is checked against MTurk's 65,535-byte limit.
  ``question_xml_bytes`` measures a HIT of n questions with given URLs, so a batch can
  be cut into HITs that fit before any is created.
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
    """One comparison as a worker sees it: an opaque id and the URL of its composed image
    (goal | left | right side by side)."""

    qid: str
    image_url: str


DEFAULT_LEGEND = (("Robot", "blue dot"), ("Goal", "green ring"))

# ---- the HIT page ---------------------------------------------------------------------
# Braces are doubled for str.format. The script keeps to what every browser MTurk
# supports (no modules); it is progressive: without it the form still works, with
# native "required" checks.
_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 0 auto; max-width: 1240px; padding: 0 12px; color: #222; }}
h1 {{ font-size: 20px; margin: 10px 0 4px; }}
.intro {{ margin: 0 0 6px; font-size: 14px; }}
#bar {{ position: sticky; top: 0; z-index: 2; background: #fff; border-bottom: 1px solid #ccc; padding: 6px 0;
  display: flex; gap: 24px; align-items: center; font-size: 14px; flex-wrap: wrap; }}
#progress {{ font-weight: bold; }}
#bar .keys kbd {{ border: 1px solid #999; border-radius: 3px; padding: 0 4px; background: #f4f4f4; }}
.legend b {{ margin-left: 8px; }}
.grid {{ display: grid; grid-template-columns: repeat(auto-fill, minmax(540px, 1fr)); gap: 10px; margin: 10px 0; }}
fieldset.q {{ margin: 0; border: 2px solid #ccc; border-radius: 6px; padding: 4px 10px 8px; min-width: 0; }}
fieldset.q:focus {{ outline: 3px solid #2a6bd1; outline-offset: 1px; }}
fieldset.q.done {{ border-color: #59a85c; background: #f3faf3; }}
fieldset.q.missing {{ border-color: #d33; background: #fff3f3; }}
legend {{ font-size: 14px; padding: 0 4px; }}
fieldset.q img {{ display: block; width: 100%; height: auto; }}
.caps {{ display: grid; grid-template-columns: {columns}; font-size: 13px; text-align: center; margin: 2px 0 6px; }}
.caps .g {{ color: #1e8c1e; font-weight: bold; }}
.opts {{ display: grid; grid-template-columns: {columns}; }}
.opts label {{ border: 1px solid #aaa; border-radius: 4px; padding: 6px 2px; text-align: center; cursor: pointer;
  font-size: 14px; }}
.opts .l {{ grid-column: 3; grid-row: 1; }} .opts .r {{ grid-column: 5; grid-row: 1; }}
.opts .u {{ grid-column: 1; grid-row: 1; }}
.opts label:has(input:checked) {{ background: #2a6bd1; color: #fff; border-color: #2a6bd1; }}
.foot {{ display: flex; gap: 16px; align-items: flex-end; margin-bottom: 24px; }}
#submitButton {{ font-size: 16px; padding: 8px 28px; }}
</style>
</head>
<body>
<h1>{title}</h1>
<p class="intro">{instructions}</p>
<div id="bar"><span id="progress"><span id="answered">0</span> of {count} answered</span>
<span class="legend">{legend}</span>
<span class="keys">Keys on the highlighted question: <kbd>&larr;</kbd> left, <kbd>&rarr;</kbd> right,
<kbd>space</kbd> don't know</span></div>
<form id="mturk_form" name="mturk_form" method="post" action="{submit_url}">
<input type="hidden" id="assignmentId" name="assignmentId" value="">
<div class="grid">
{questions}
</div>
<div class="foot"><p><label for="comment">Comments (optional)</label><br>
<textarea id="comment" name="comment" rows="2" cols="60" maxlength="{max_text}"></textarea></p>
<p><input type="submit" id="submitButton" value="Submit"></p></div>
</form>
<script>
(function () {{
  var params = new URLSearchParams(window.location.search);
  var id = params.get("assignmentId") || "";
  var form = document.getElementById("mturk_form");
  document.getElementById("assignmentId").value = id;
  if (id === "" || id === "ASSIGNMENT_ID_NOT_AVAILABLE") {{
    document.getElementById("submitButton").disabled = true;
  }}
  var sub = params.get("turkSubmitTo");
  if (sub) {{ form.action = sub.replace(/\\/$/, "") + "/mturk/externalSubmit"; }}
  var qs = Array.prototype.slice.call(document.querySelectorAll("fieldset.q"));
  function answered(q) {{ return !!q.querySelector("input:checked"); }}
  function update() {{
    var n = 0;
    qs.forEach(function (q) {{
      var done = answered(q);
      q.classList.toggle("done", done);
      if (done) {{ q.classList.remove("missing"); n++; }}
    }});
    document.getElementById("answered").textContent = n;
  }}
  function next(from) {{
    for (var k = 1; k <= qs.length; k++) {{
      var q = qs[(from + k) % qs.length];
      if (!answered(q)) {{ q.focus(); q.scrollIntoView({{block: "center"}}); return; }}
    }}
    document.getElementById("submitButton").focus();
  }}
  var keys = {{ArrowLeft: "left", ArrowRight: "right", " ": "unknown"}};
  qs.forEach(function (q, k) {{
    q.addEventListener("change", update);
    q.addEventListener("keydown", function (e) {{
      var value = keys[e.key];
      if (!value || e.altKey || e.ctrlKey || e.metaKey) {{ return; }}
      e.preventDefault();
      q.querySelector("input[value='" + value + "']").checked = true;
      update();
      next(k);
    }});
  }});
  form.addEventListener("invalid", function () {{
    qs.forEach(function (q) {{ if (!answered(q)) {{ q.classList.add("missing"); }} }});
  }}, true);
  update();
  if (qs.length) {{ qs[0].focus({{preventScroll: true}}); }}
}})();
</script>
</body>
</html>
"""

_QUESTION = """<fieldset class="q" data-qid="{qid}" tabindex="0">
<legend>{number}. Which robot position is closer to the goal?</legend>
<img data-role="comparison" src="{image}" alt="goal, left position, right position" width="{width}" height="{height}">
<div class="caps"><span class="g">Goal</span><span></span><span>Left</span><span></span><span>Right</span></div>
<div class="opts"><label class="l"><input type="radio" name="{qid}" value="left" required> Left is closer</label>
<label class="r"><input type="radio" name="{qid}" value="right" required> Right is closer</label>
<label class="u"><input type="radio" name="{qid}" value="unknown" required> I don't know</label></div>
</fieldset>"""

DEFAULT_INSTRUCTIONS = (
    "Each question shows a goal (left panel) and two positions of the same robot. "
    "Pick the position from which the robot would reach the goal sooner, walls included. "
    "If you cannot tell, choose \"I don't know\". Some questions have known answers and are used to check quality."
)


def _legend_html(legend, esc) -> str:
    return " ".join(f"<b>{esc(name)}:</b> {esc(text)}" for name, text in legend)


def build_question_html(questions: list[QuestionView], title: str, instructions: str = DEFAULT_INSTRUCTIONS,
                        submit_url: str = SUBMIT_URLS["sandbox"], legend=DEFAULT_LEGEND,
                        panel_px: int = 128, gap_px: int = 8) -> str:
    """The HIT page: a complete HTML document; every inserted value is escaped. ``{n}``
    in ``title`` becomes the number of questions. ``legend``: (name, what it looks like)
    pairs (the env's ``label_legend``); ``panel_px`` / ``gap_px``: the composed image's
    panel width and the gap between panels, so the captions sit under their panels."""
    esc = lambda s: html.escape(str(s), quote=True)  # noqa: E731
    if panel_px < 1 or gap_px < 0:
        raise ValueError(f"panel_px must be >= 1 and gap_px >= 0, got {panel_px}, {gap_px}")
    title = str(title).replace("{n}", str(len(questions)))
    width, height = 3 * panel_px + 2 * gap_px, panel_px
    blocks = []
    for n, q in enumerate(questions, start=1):
        if not _QID_RE.match(q.qid):
            raise ValueError(f"question id {q.qid!r} is not accepted; use 'q' and two digits, e.g. 'q03'")
        blocks.append(_QUESTION.format(qid=esc(q.qid), number=n, image=esc(q.image_url), width=width, height=height))
    columns = f"{panel_px}fr {gap_px}fr {panel_px}fr {gap_px}fr {panel_px}fr"
    return _PAGE.format(title=esc(title), instructions=esc(instructions), submit_url=esc(submit_url),
                        questions="\n".join(blocks), max_text=MAX_FREE_TEXT_CHARS, count=len(questions),
                        legend=_legend_html(legend, esc), columns=columns)


def question_xml_bytes(n_questions: int, image_url: str, title: str, **page_options) -> int:
    """Bytes of the Question XML of a HIT with ``n_questions`` questions, each linking
    ``image_url`` (a URL as long as the real ones: presigned URLs of one store differ in
    their key's hash and signature, not in length)."""
    views = [QuestionView(f"q{k:02d}", image_url) for k in range(n_questions)]
    return len(_html_question_document(build_question_html(views, title, **page_options)).encode("utf-8"))


def _html_question_document(page: str, frame_height: int = 0) -> str:
    cdata = page.replace("]]>", "]]]]><![CDATA[>")
    return (f'<HTMLQuestion xmlns="{HTML_QUESTION_NS}"><HTMLContent><![CDATA[\n{cdata}\n]]></HTMLContent>'
            f"<FrameHeight>{int(frame_height)}</FrameHeight></HTMLQuestion>")


def wrap_html_question(page: str, frame_height: int = 0) -> str:
    """An HTMLQuestion XML document around ``page``; refuses documents over MTurk's limit."""
    doc = _html_question_document(page, frame_height)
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
        elif tag == "img" and self.questions and a.get("data-role") == "comparison":
            self.questions[-1]["image"] = a.get("src", "")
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
    return [QuestionView(q["qid"], q.get("image", "")) for q in parser.questions]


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


def unreadable_feedback(reason: str, paid: bool) -> str:
    """What the worker is told when their submission could not be read: approved and paid
    with its answers unused (``paid``, the default rule: the fault may be ours), or not
    accepted."""
    if paid:
        text = ("Your submission could not be read, which may be our fault or MTurk's: it is approved and paid, "
                f"but its answers are not used. ({reason})")
    else:
        text = f"Your submission could not be read, so it cannot be accepted. ({reason})"
    return text[:MAX_FEEDBACK_CHARS]


def review_assignment(parsed: ParsedAnswers, questions: list[dict], rules: ReviewRules) -> Review:
    """Apply the filter. ``questions`` are the HIT's manifest entries: dicts with ``qid``,
    ``kind`` ("control" or "target") and, for controls, ``expected`` ("left" or "right")."""
    if not parsed.readable:
        return Review(False, unreadable_feedback(parsed.reason or "", paid=False), 0, len(questions), 0, 0, 0)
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
