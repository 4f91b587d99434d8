"""cookstate.runtime.towers.tokenizer against open_clip's own tokenizer (ViT-B-32's SimpleTokenizer).

The reference comparisons need open_clip, which the dev/CI environment has; the runtime module
uses the same regex and ftfy as open_clip, and must not import torch or open_clip.
"""

from __future__ import annotations

import ast
import hashlib
import html
import html.entities
import random
import sys
import time
import unicodedata
from pathlib import Path

import numpy as np
import pytest
from conftest import run_torch_free
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cookstate.runtime.towers import tokenizer as tk
from cookstate.runtime.towers.tokenizer import ClipTokenizer, clean_text, vocab_sha256

# sha256 of OpenAI CLIP's bpe_simple_vocab_16e6.txt.gz
CLIP_VOCAB_SHA256 = "924691ac288e54409236115652ad4aa250f48203de50a9e4722a6ecd48d6804a"

COOKING_PROMPTS = [
    "Boiling water",
    "Not boiling water",
    "Boiling and bubbling water",
    "Not boiling liquid water",
    "Water that is boiling",
    "Water that is not boiling",
    "Water that is boiling and bubbling",
    "Water that is not boiling and liquid",
    "Melted butter",
    "Unmelted butter",
    "Melted liquid butter",
    "Unmelted solid butter",
    "Butter that has melted",
    "Butter that has not melted",
    "Butter that has melted and turned to liquid",
    "Butter that has not melted and remains solid",
    "Cooked egg",
    "Uncooked egg",
    "Cooked and whitened egg",
    "Uncooked and raw egg",
    "Egg that has been cooked",
    "Egg that has not been cooked",
    "Egg that has been cooked and turned white",
    "Egg that has not been cooked and is raw",
    "Sauteed onions",
    "Unsauteed onions",
    "Sauteed and candied onions",
    "Still raw and white onions",
    "Onions that have been sauteed",
    "Onions that have not been sauteed",
    "Onions that have been sauteed and candied",
    "Onions that have not been sauteed and are still raw",
]

LONG_SENTENCES = [
    " ".join(COOKING_PROMPTS),  # far beyond 77 tokens
    "a photo of " + "very " * 80 + "hot water",
    "Boiling, bubbling, steaming, simmering, roiling water; " * 8,
    "1 2 3 4 5 6 7 8 9 0 " * 10,
    "🔥" * 100,
    "supercalifragilisticexpialidocious " * 20,
    "日本語のテキストはとても長くなることがあります。" * 5,
    # exactly at the boundary: 75 body tokens (+ sot/eot = 77), 76 and 77 body tokens
    "a " * 75,
    "a " * 76,
    "a " * 77,
]

HAND_WRITTEN = [
    # punctuation
    "Hello, world!",
    "Wait... what?!",
    "(boiling) [water] {pot}",
    "a-b_c/d\\e|f",
    "#1 @home ~50% ^_^",
    "“boiling”",
    "‘simmering’",
    "„Wasser“",
    "«eau»",
    "— en–dash — em—dash",
    "it’s done",
    "…",
    "!!!???",
    "<b>bold</b>",
    "a < b > c",
    "x<y",
    "e-mail: chef@example.com",
    "https://example.com/recipe?id=3&x=4",
    # digits and numbers
    "100°C",
    "212 °F",
    "3.5kg",
    "½ cup",
    "¼ tsp",
    "²",
    "x²+y³",
    "Ⅻ",
    "ⅻ o'clock",
    "一二三",
    "〇",
    "٣٤٥",
    "१२३",
    "①②③",
    "1,000,000",
    "2024-05-01",
    "10:30am",
    "$4.99",
    "€5",
    "£3",
    "¥100",
    "50%",
    "10³",
    # accents, NFC/NFD
    "café",
    "crème brûlée",
    "Ångström",
    "cafe\u0301",
    "Cafe\u0301 Cre\u0300me",
    "A\u030angstro\u0308m",
    "naïve façade",
    "jalapeño",
    "smørrebrød",
    "İstanbul",
    "straße",
    "ẞ",
    "hors d'œuvre",
    "bœuf",
    "Æble",
    "ŉ",
    "Ĳssel",
    "ǅemal",
    "ǉubljana",
    # emoji
    "🍳 frying an egg",
    "👩‍🍳 chef",
    "👨‍👩‍👧‍👦",
    "👍🏽 👍🏿",
    "🇯🇵🇫🇷",
    "❤️",
    "🏴\U000e0067\U000e0062\U000e0077\U000e006c\U000e0073\U000e007f",
    "🔥🔥🔥 hot",
    "🫕🥘🍲",
    "😀😃😄",
    "☕️",
    "©®™",
    # other scripts
    "日本語",
    "中文",
    "한국어",
    "русский",
    "العربية",
    "हिन्दी",
    "ไทย",
    "Ελληνικά",
    "עברית",
    "Tiếng Việt",
    "ｶﾀｶﾅ",
    "ﾃﾞｰﾀ",
    "お湯が沸騰している",
    "沸腾的水",
    "끓는 물",
    "кипящая вода",
    "ماء مغلي",
    "उबलता पानी",
    "น้ำเดือด",
    "βραστό νερό",
    "ᾳ ῼ",
    "ΣΊΣΥΦΟΣ",
    # HTML entities
    "&amp;",
    "&lt;b&gt;",
    "&#39;",
    "&amp;amp;",
    "fish &amp; chips",
    "&quot;hot&quot;",
    "&ldquo;x&rdquo;",
    "&#8220;boiling&#8221;",
    "&#x27;s",
    "&EACUTE;cole",
    "&eacute;",
    "&nbsp;hot&nbsp;",
    "&copy; 2024",
    "&lt;start_of_text&gt;",
    "a &lt; b",
    "5 &gt; 3 < 4",
    "&ldquo;x&rdquo;\n<b>&ldquo;y&rdquo;</b>\n&ldquo;z&rdquo;",
    "&notanentity;",
    "&#59;",
    "&#xD800;",
    "AT&T",
    "&&&",
    "&amp",
    # curly quotes, ligatures, widths
    "ﬁsh",
    "ﬂour",
    "ﬀ ﬃ ﬄ ﬅ ﬆ",
    "ＢＯＩＬＩＮＧ",
    "ｂｏｉｌｉｎｇ　ｗａｔｅｒ",
    "１００℃",
    "Ｈｅｌｌｏ！",
    "ʼokina",
    "‛reversed‟",
    # whitespace
    "  extra   spaces  ",
    "tabs\tand\ttabs",
    "new\nlines\n",
    "crlf\r\nline",
    "cr\ronly",
    "\u2028sep\u2029",
    "non\u00a0breaking\u00a0space",
    "narrow\u202fnbsp",
    "zero\u200bwidth\u200bspace",
    "zwj\u200dzwnj\u200c",
    "\ufeffbom",
    "ideographic\u3000space",
    "",
    " ",
    "\t\n",
    "\u00a0",
    "\u200b",
    # contractions and apostrophes
    "it's",
    "don't",
    "WE'LL",
    "I'M",
    "you're",
    "they've",
    "she'd",
    "'sand",
    "'s",
    "''s",
    "x'",
    "'",
    "rock'n'roll",
    "it'ſ",
    "ſtraße",
    "Don'T",
    "it' s",
    "o'clock's",
    # special tokens written in the text
    "<start_of_text>",
    "<end_of_text>",
    "a<start_of_text>b",
    "<<start_of_text>",
    "<ſtart_of_text>",
    "<START_OF_TEXT>",
    "<end_of_text><end_of_text>",
    # control characters
    "bell\x07char",
    "null\x00byte",
    "del\x7fchar",
    "esc\x1b[31mred\x1b[0m",
    "vt\x0bff\x0c",
    "\x1c\x1d\x1e\x1f",
    "next\x85line",
    "c1 \x93quoted\x94",
    "c1 \x80 euro",
    "c1 \x81 unassigned",
    "lrm\u200emark",
    "rlo\u202etext",
    "\u206adeprecated",
    "obj\ufffcrepl",
    "\ufffd",
    "\u0345",
]

FRAGMENTS = [
    "boiling",
    "water",
    "Melted",
    "butter",
    "egg",
    "raw",
    "onions",
    "candied",
    "sauteed",
    "that has",
    "not",
    "been",
    "cooked",
    "!",
    "?",
    ",",
    ".",
    "...",
    "'s",
    "'ll",
    "don't",
    "100°C",
    "3.5kg",
    "½",
    "²",
    "Ⅻ",
    "一二三",
    "café",
    "cafe\u0301",
    "crème brûlée",
    "Ångström",
    "🍳",
    "👩‍🍳",
    "👍🏽",
    "🔥",
    "日本語",
    "中文",
    "한국어",
    "русский",
    "العربية",
    "हिन्दी",
    "ไทย",
    "Ελληνικά",
    "&amp;",
    "&lt;b&gt;",
    "&#39;",
    "&amp;amp;",
    "“quoted”",
    "ﬁsh",
    "ﬂour",
    "ＢＯＩＬＩＮＧ",
    "\u00a0",
    "\u200b",
    "\t",
    "\n",
    "\r\n",
    "  ",
    "<start_of_text>",
    "'sand",
    "WE'LL",
    "x²",
    "$4.99",
    "(",
    ")",
    "-",
    "_",
    "/",
    "\x07",
    "12",
    "0",
    "Tiếng",
    "ｶﾀｶﾅ",
    "&ldquo;",
    "<",
    ">",
    "#",
]
SEPARATORS = [" ", " ", " ", "", "\t", "\n", ", ", "  "]


def _generated_corpus(count: int = 300, seed: int = 20240501) -> list[str]:
    rng = random.Random(seed)
    out = []
    for _ in range(count):
        parts = [rng.choice(FRAGMENTS) for _ in range(rng.randint(1, 9))]
        text = parts[0]
        for part in parts[1:]:
            text += rng.choice(SEPARATORS) + part
        if rng.random() < 0.3:
            text = text.upper() if rng.random() < 0.5 else text.title()
        out.append(text)
    return out


CORPUS = COOKING_PROMPTS + LONG_SENTENCES + HAND_WRITTEN + _generated_corpus()


@pytest.fixture(scope="module")
def ours() -> ClipTokenizer:
    return ClipTokenizer()


@pytest.fixture(scope="module")
def open_clip():
    import open_clip  # the reference implementation; installed with the dev extras

    return open_clip


@pytest.fixture(scope="module")
def ref(open_clip):
    return open_clip.get_tokenizer("ViT-B-32")


def _ref_array(ref, texts, context_length=77) -> np.ndarray:
    return ref(texts, context_length=context_length).numpy().astype(np.int64)


def _show_mismatches(ours, ref, texts, context_length=77) -> list[str]:
    a = ours(texts, context_length=context_length)
    b = _ref_array(ref, texts, context_length)
    return [
        f"{t!r}: ours={a[i][:12].tolist()} ref={b[i][:12].tolist()}"
        for i, t in enumerate(texts)
        if not np.array_equal(a[i], b[i])
    ]


# --------------------------------------------------------------------------------------
# Token ids equal open_clip's
# --------------------------------------------------------------------------------------


def test_corpus_is_a_few_hundred_sentences():
    assert len(CORPUS) >= 400
    assert len(set(CORPUS)) >= 350


def test_cooking_prompts_match_open_clip(ours, ref):
    a = ours(COOKING_PROMPTS)
    b = _ref_array(ref, COOKING_PROMPTS)
    assert a.shape == b.shape == (32, 77)
    assert a.dtype == np.int64
    np.testing.assert_array_equal(a, b)


def test_whole_corpus_matches_open_clip(ours, ref):
    a = ours(CORPUS)
    b = _ref_array(ref, CORPUS)
    assert a.shape == b.shape == (len(CORPUS), 77)
    assert not _show_mismatches(ours, ref, CORPUS)
    np.testing.assert_array_equal(a, b)


def test_encode_matches_open_clip_without_special_tokens(ours, ref):
    for text in CORPUS:
        assert ours.encode(text) == ref.encode(text), repr(text)


def test_long_sentences_are_truncated_like_open_clip(ours, ref):
    a = ours(LONG_SENTENCES)
    np.testing.assert_array_equal(a, _ref_array(ref, LONG_SENTENCES))
    assert len(ours.encode(LONG_SENTENCES[0])) > 77
    row = a[0]
    assert row[0] == ours.sot_token_id and row[-1] == ours.eot_token_id and (row != 0).all()
    # boundary: 75 body tokens fit untouched, 76 lose their last token to eot
    fits, over = ours(["a " * 75, "a " * 76])
    assert fits[-1] == ours.eot_token_id and fits[-2] == ours.encode("a")[0]
    assert over[-1] == ours.eot_token_id and (over[1:-1] == ours.encode("a")[0]).all()


@pytest.mark.parametrize("context_length", [1, 2, 5, 16, 77, 100])
def test_other_context_lengths_match_open_clip(ours, ref, context_length):
    texts = COOKING_PROMPTS[:8] + LONG_SENTENCES[:3] + ["", "hello"]
    a = ours(texts, context_length=context_length)
    assert a.shape == (len(texts), context_length)
    np.testing.assert_array_equal(a, _ref_array(ref, texts, context_length))


def test_single_string_and_empty_inputs(ours, ref):
    a = ours("Melted liquid butter")
    assert a.shape == (1, 77)
    np.testing.assert_array_equal(a, _ref_array(ref, "Melted liquid butter"))
    empty = ours("")
    assert empty[0, 0] == ours.sot_token_id and empty[0, 1] == ours.eot_token_id and not empty[0, 2:].any()
    np.testing.assert_array_equal(ours(["", " ", "\n\t "]), _ref_array(ref, ["", " ", "\n\t "]))
    assert ours([]).shape == (0, 77)
    np.testing.assert_array_equal(ours(("a", "b")), ours(["a", "b"]))  # any sequence of str


def test_special_attributes_match_open_clip(ours, ref):
    assert ours.sot_token_id == ref.sot_token_id == 49406
    assert ours.eot_token_id == ref.eot_token_id == 49407
    assert ours.vocab_size == ref.vocab_size == 49408
    assert ours.context_length == ref.context_length == 77
    assert ClipTokenizer(context_length=32).context_length == 32
    assert ClipTokenizer(context_length=32)("hi").shape == (1, 32)


def test_pre_tokens_come_from_open_clips_own_pattern(ref):
    assert tk._PRE_TOKEN.pattern == ref.pat.pattern
    assert tk._PRE_TOKEN.flags == ref.pat.flags


def test_every_code_point_of_the_basic_plane_matches_open_clip(ours, ref):
    """Each code point c is probed as 'a' + c + '! ', whose split tells letter / number / other / dropped
    apart; the other planes are left to the generated test below (the whole range takes ~15 s)."""
    probe = "".join("a" + chr(cp) + "! " for cp in range(0x10000) if not 0xD800 <= cp <= 0xDFFF)
    assert ours.encode(probe) == ref.encode(probe)


MOJIBAKE = [
    "CafÃ©",  # UTF-8 read as Latin-1
    "Caf&Atilde;&copy;",  # the same, written as entities: ftfy unescapes before it repairs
    "â€œBoilingâ€\x9d water",  # curly quotes read as Windows-1252
    "crÃ¨me brÃ»lÃ©e",
    "ðŸ”¥ hot",  # an emoji read as Windows-1252
    "3×²",  # legitimate pairs that ftfy's heuristic takes for mojibake
    "É°",
    "à½",
]


def test_mojibake_is_repaired_as_open_clip_does(ours, ref):
    for text in MOJIBAKE:
        assert ours.encode(text) == ref.encode(text), repr(text)
    assert ours.encode("CafÃ©") == ours.encode("Café") != ours.encode("cafã©")
    assert "NOT reproduced" not in tk.__doc__ and "fix_encoding" not in tk.__doc__


# Text that stresses each cleaning step: scripts, emoji sequences, combining marks, invisible and
# line-breaking characters, HTML entities, mojibake, contractions and the special tokens.
SCRIPT_RANGES = [
    (0x41, 0x7A),  # ASCII letters
    (0xC0, 0x24F),  # Latin-1 and Latin Extended
    (0x370, 0x3FF),  # Greek
    (0x400, 0x4FF),  # Cyrillic
    (0x530, 0x58F),  # Armenian
    (0x590, 0x5FF),  # Hebrew
    (0x600, 0x6FF),  # Arabic
    (0x900, 0x97F),  # Devanagari
    (0xB80, 0xBFF),  # Tamil
    (0xE00, 0xE7F),  # Thai
    (0x10A0, 0x10FF),  # Georgian
    (0x1200, 0x137F),  # Ethiopic
    (0x1E00, 0x1FFF),  # Latin Extended Additional, Greek Extended (ᾳ, ῼ)
    (0x2150, 0x218F),  # number forms (½, Ⅻ)
    (0x2460, 0x24FF),  # enclosed alphanumerics
    (0x3040, 0x30FF),  # Hiragana, Katakana
    (0x4E00, 0x4FFF),  # CJK
    (0xAC00, 0xAD00),  # Hangul
    (0xFB00, 0xFB4F),  # ligatures (ﬁ, ﬂ)
    (0xFF00, 0xFFEF),  # full- and half-width forms
    (0x1D400, 0x1D7FF),  # mathematical alphanumerics
    (0x20000, 0x2A6DF),  # CJK Extension B
]
EMOJI = ["🍳", "🔥", "👩", "👨", "👧", "🍲", "❤", "☕", "🏴", "🇯", "🇵", "👍"]
SKIN_TONES = ["", "\U0001f3fb", "\U0001f3fd", "\U0001f3ff"]
INVISIBLE = ["\u200b", "\u200c", "\u200d", "\u2060", "\ufeff", "\u00ad", "\u200e", "\u200f", "\u202e", "\u2066"]
INVISIBLE += ["\u180e", "\ufe0f", "\U000e0067", "\x00", "\x07", "\x1b[31m", "\x7f", "\x93", "\x81"]
LINE_BREAKS = ["\n", "\r", "\r\n", "\v", "\f", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029", "\t", " "]
LINE_BREAKS += ["  ", "\u00a0", "\u3000", "\u202f", "\u2009"]
ENTITY_NAMES = sorted(html.entities.html5)  # with and without the ';', as browsers accept them
WORDS = ["boiling", "Water", "it's", "WE'LL", "don't", "'s", "ſtraße", "100°C", "3.5kg", "<b>", "</b>", "<", "&"]
WORDS += ["<start_of_text>", "<END_OF_TEXT>", "<ſtart_of_text>", "a<end_of_text>b"]

emoji_sequence = st.lists(
    st.tuples(st.sampled_from(EMOJI), st.sampled_from(SKIN_TONES)).map("".join), min_size=1, max_size=4
).map("\u200d".join)
script_text = st.one_of(
    *(st.text(st.characters(min_codepoint=a, max_codepoint=b), max_size=6) for a, b in SCRIPT_RANGES)
)
combining = st.tuples(
    st.sampled_from("aeoAEOnuαиא"), st.text(st.characters(categories=["Mn", "Mc", "Me"]), min_size=1, max_size=3)
).map("".join)
entity = st.one_of(
    st.sampled_from(ENTITY_NAMES).map(lambda name: "&" + name),
    st.sampled_from(ENTITY_NAMES).map(lambda name: "&" + name.upper()),
    st.integers(0, 0x10FFFF).map(lambda cp: f"&#{cp};"),
    st.integers(0, 0x10FFFF).map(lambda cp: f"&#x{cp:x};"),
    st.sampled_from(["&amp;lt;", "&amp;amp;", "&amp;#39;", "&lt;b&gt;", "&#128293;"]),
)
mojibake = st.tuples(
    st.text(st.characters(max_codepoint=0x2FFF) | st.sampled_from(EMOJI + ["“", "”", "’", "€", "—"]), max_size=8),
    st.sampled_from(["latin-1", "cp1252"]),
).map(lambda pair: pair[0].encode("utf-8").decode(pair[1], errors="replace"))
piece = st.one_of(
    script_text,
    emoji_sequence,
    combining,
    st.sampled_from(INVISIBLE),
    st.sampled_from(LINE_BREAKS),
    entity,
    mojibake,
    st.sampled_from(WORDS),
    st.characters(),  # anything, other planes and lone surrogates included
)
hard_text = st.lists(piece, max_size=10).map("".join)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=hard_text)
def test_generated_text_matches_open_clip(ours, ref, text):
    assert clean_text(text) == ref.clean_fn(text)
    assert ours.encode(text) == ref.encode(text)
    np.testing.assert_array_equal(ours(text), _ref_array(ref, text))


# --------------------------------------------------------------------------------------
# Vocabulary file and licence
# --------------------------------------------------------------------------------------


def test_shipped_vocab_is_clips(open_clip):
    shipped = tk.default_vocab_path()
    assert shipped.is_file()
    assert vocab_sha256() == CLIP_VOCAB_SHA256
    assert vocab_sha256(shipped) == hashlib.sha256(shipped.read_bytes()).hexdigest()
    original = Path(open_clip.__file__).parent / "bpe_simple_vocab_16e6.txt.gz"
    assert vocab_sha256(original) == vocab_sha256()


def test_licence_notice_ships_beside_the_vocab():
    notice = tk.default_vocab_path().parent / "LICENSE-clip-vocab.txt"
    text = notice.read_text(encoding="utf-8")
    assert "MIT License" in text
    assert "Copyright (c) 2021 OpenAI" in text
    assert "Permission is hereby granted, free of charge" in text
    assert "bpe_simple_vocab_16e6.txt.gz" in text


def test_explicit_vocab_path(ours):
    other = ClipTokenizer(vocab_path=str(tk.default_vocab_path()), context_length=77)
    np.testing.assert_array_equal(other(COOKING_PROMPTS), ours(COOKING_PROMPTS))


def test_bad_vocab_file_is_rejected(tmp_path):
    import gzip

    bad = tmp_path / "vocab.txt.gz"
    with gzip.open(bad, "wt", encoding="utf-8") as fh:
        fh.write("#version: 0.2\ni n\n")
    with pytest.raises(ValueError, match="merges"):
        ClipTokenizer(vocab_path=bad)


# --------------------------------------------------------------------------------------
# Input checking
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [None, 5, 3.5, b"bytes", bytearray(b"x"), object()])
def test_non_string_input_raises_type_error(ours, bad):
    with pytest.raises(TypeError):
        ours(bad)
    with pytest.raises(TypeError, match="str"):
        ours.encode(bad)


def test_non_string_item_raises_type_error(ours):
    with pytest.raises(TypeError, match=r"texts\[1\]"):
        ours(["fine", 3])
    with pytest.raises(TypeError):
        ours([b"bytes"])


@pytest.mark.parametrize("bad", [0, -1])
def test_bad_context_length_raises_value_error(ours, bad):
    with pytest.raises(ValueError, match="context_length"):
        ours("hi", context_length=bad)
    with pytest.raises(ValueError, match="context_length"):
        ClipTokenizer(context_length=bad)


@pytest.mark.parametrize("bad", [7.0, "77", True])
def test_non_integer_context_length_raises_type_error(ours, bad):
    with pytest.raises(TypeError, match="context_length"):
        ours("hi", context_length=bad)


# --------------------------------------------------------------------------------------
# Runtime constraints: stdlib, numpy, regex and ftfy only, no torch; speed
# --------------------------------------------------------------------------------------


def test_module_imports_only_stdlib_numpy_regex_and_ftfy():
    tree = ast.parse(Path(tk.__file__).read_text(encoding="utf-8"))
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            roots.add(node.module.split(".")[0])
    assert {"regex", "ftfy"} <= roots <= set(sys.stdlib_module_names) | {"numpy", "regex", "ftfy", "__future__"}, roots


def test_tokenizer_works_where_torch_and_open_clip_cannot_be_imported(ours):
    code = (
        "import sys, cookstate.runtime.towers.tokenizer as t; print(t.ClipTokenizer()('CafÃ© Boiling water')[0, :6].tolist()); "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'open_clip'}))"
    )
    result = run_torch_free(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [str(ours("Café Boiling water")[0, :6].tolist()), "[]"]


def test_library_versions_are_the_installed_ones():
    import ftfy
    import regex

    assert tk.library_versions() == {"regex": regex.__version__, "ftfy": ftfy.__version__}


def test_one_prompt_takes_well_under_a_millisecond(ours):
    prompts = COOKING_PROMPTS
    ours(prompts)  # warm the cache
    start = time.perf_counter()
    rounds = 20
    for _ in range(rounds):
        for prompt in prompts:
            ours(prompt)
    per_prompt = (time.perf_counter() - start) / (rounds * len(prompts))
    assert per_prompt < 1e-3, f"{per_prompt * 1e6:.0f} us per prompt"


def test_cleaning_examples():
    assert clean_text("  “Boiling”\u00a0&amp;\tﬁzzing  ") == '"boiling" & fizzing'
    assert clean_text("ＢＯＩＬＩＮＧ　ＷＡＴＥＲ") == "boiling water"
    assert clean_text("cafe\u0301") == unicodedata.normalize("NFC", "café")
    assert clean_text("esc\x1b[31mred\x1b[0m") == "escred"
    assert clean_text("&ldquo;x&rdquo;") == '"x"'
    assert clean_text("<b>&ldquo;x&rdquo;</b>") == "<b>\u201cx\u201d</b>"  # ftfy leaves HTML alone
    assert clean_text("CafÃ©") == "café"
