"""Version 4 of the synthetic speaker's audio: real synthesized speech.

Sentences spoken by espeak-ng and flite, joined with pauses, augmented (level, noise,
room, equalisation, a sample-rate round trip), and the timeline the gestures are
placed from (phrases, syllable nuclei, stresses) detected in the clean speech itself.
Details: docs/ARCHITECTURE.md, "core/lab/synth.py", version 4.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile

import numpy as np

from ..errors import AngieInputError

INSTALL = "apt-get install espeak-ng flite"

# ------------------------------------------------------------------------- voices
# A voice is "engine:name".  The split is by dialect and by variant so that an unheard
# voice is new in both: the training pool uses the en-us, en-gb and en-gb-x-rp
# dialects with the variants m1 m3 m4 f2 f3 f4 and flite's slt and rms; the unheard pool
# other dialects (Caribbean, New York, Scotland), other variants (m2 m5 m6 m7 f5 klatt),
# German, French and Spanish, and flite's awb and kal16.
TRAIN_VOICES = ("espeak-ng:en-us", "espeak-ng:en-us+m3", "espeak-ng:en-us+f3", "espeak-ng:en-us+f4",
                "espeak-ng:en-gb", "espeak-ng:en-gb+m4", "espeak-ng:en-gb+f2",
                "espeak-ng:en-gb-x-rp+m1", "flite:slt", "flite:rms")
UNHEARD_VOICES = ("espeak-ng:en-029+m2", "espeak-ng:en-us-nyc+f5", "espeak-ng:en-gb-scotland+m7",
                  "espeak-ng:en-us+klatt", "espeak-ng:de+m6", "espeak-ng:fr+f3", "espeak-ng:es+m5",
                  "flite:awb", "flite:kal16")
VOICE_SETS = {"train": TRAIN_VOICES, "unheard": UNHEARD_VOICES, "all": TRAIN_VOICES + UNHEARD_VOICES}
# flite's mean pitch of each voice (Hz; `int_f0_target_mean` is scaled from it; rms and
# awb ignore it, slt and kal16 follow it)
FLITE_F0 = {"slt": 170.0, "rms": 100.0, "awb": 110.0, "kal16": 105.0}
P_BASE_VOICE = 0.7          # a clip speaks with its speaker's base voice, else another of the pool

SENTENCES = {
    "en": [
        "Good morning, everyone, and thank you for coming out so early.",
        "Today I want to talk about three things, and the last one matters most.",
        "Let me start with a short story from last spring.",
        "We had a plan, a budget and a deadline, and we lost all three in a week.",
        "So what did we actually learn from that?",
        "The answer, it turns out, is surprisingly simple.",
        "If you look at this chart, the line goes up and then it flattens out.",
        "Nobody expected that, least of all the people who drew it.",
        "I asked my team a question I should have asked months before.",
        "Why are we doing this at all?",
        "It took us a long time to agree on an answer.",
        "Now, some of you are probably thinking that this sounds too easy.",
        "You are right to be sceptical, and I was too.",
        "Here is the part that changed my mind.",
        "We measured everything twice, once in the lab and once at home.",
        "The numbers did not match, and that was the interesting part.",
        "Small changes, made every day, add up faster than you think.",
        "I will give you an example that everybody here knows.",
        "Think about the last time you tried to learn something new.",
        "At first it was hard, then it was boring, and then suddenly it was fun.",
        "That is exactly what happened to our product.",
        "We shipped it on a Friday, which was a terrible idea.",
        "By Monday morning we had a thousand messages waiting for us.",
        "Most of them were kind, and a few of them were very angry.",
        "Honestly, the angry ones taught us the most.",
        "So we rebuilt the whole thing from the ground up.",
        "It was slower at first, but it was finally reliable.",
        "Let me show you what it looks like today.",
        "On the left you see the old version, and on the right the new one.",
        "Notice how much quieter the second picture is.",
        "That is not an accident, we designed it that way.",
        "Of course, there is still a lot of work to do.",
        "We need better tools, more time, and a little bit of luck.",
        "But I am more optimistic now than I have ever been.",
        "Before I finish, I want to thank a few people.",
        "Without them, none of this would have been possible.",
        "Do you remember what I said at the very beginning?",
        "Well, I was only half right, and I am happy to admit it.",
        "Thanks again, and I think we have a few minutes for questions.",
        "Yes, in the back, go ahead, what would you like to know?",
        "That is a great question, and I get it quite often.",
        "The short answer is no, the long answer is maybe.",
        "I had coffee with my neighbour yesterday, and she told me something funny.",
        "Could you pass me the notes on the table, please?",
        "We should probably leave before the traffic gets any worse.",
        "I am not sure, but I think the train leaves at half past six.",
    ],
    "de": [
        "Guten Morgen zusammen, schön, dass ihr alle da seid.",
        "Heute möchte ich euch von unserem neuen Projekt erzählen.",
        "Am Anfang hat fast nichts funktioniert, aber wir haben weitergemacht.",
        "Die Zahlen sehen gut aus, doch die Arbeit ist noch lange nicht fertig.",
        "Habt ihr dazu noch Fragen, oder sollen wir weitermachen?",
        "Ich glaube, das war die beste Entscheidung des ganzen Jahres.",
    ],
    "fr": [
        "Bonjour à tous, et merci d'être venus si nombreux.",
        "Aujourd'hui, je voudrais vous parler de notre nouveau projet.",
        "Au début, rien ne marchait, mais nous avons continué quand même.",
        "Les chiffres sont bons, mais il reste encore beaucoup à faire.",
        "Est-ce que vous avez des questions avant que je continue?",
        "Je crois que c'était la meilleure décision de l'année.",
    ],
    "es": [
        "Buenos días a todos, y gracias por venir tan temprano.",
        "Hoy quiero hablarles de nuestro nuevo proyecto.",
        "Al principio nada funcionaba, pero seguimos adelante.",
        "Los números son buenos, pero todavía queda mucho trabajo.",
        "¿Tienen alguna pregunta antes de que siga?",
        "Creo que fue la mejor decisión de todo el año.",
    ],
}


def voice_language(name: str) -> str:
    """The language of a voice's sentences: its espeak-ng language code, English for flite."""
    engine, v = name.split(":", 1)
    lang = v.split("+")[0].split("-")[0]
    return lang if engine == "espeak-ng" and lang in SENTENCES else "en"


def voice_split(name: str) -> str:
    return "train" if name in TRAIN_VOICES else ("unheard" if name in UNHEARD_VOICES else "custom")


def voice_pool(voices) -> tuple:
    """A pool name of VOICE_SETS or a list of voice names -> tuple of names."""
    if isinstance(voices, str):
        if voices not in VOICE_SETS:
            raise AngieInputError(f"--voices {voices} must be one of {', '.join(sorted(VOICE_SETS))}")
        return VOICE_SETS[voices]
    pool = tuple(voices)
    bad = [v for v in pool if not isinstance(v, str) or v.split(":", 1)[0] not in ("espeak-ng", "flite")
           or ":" not in v]
    if not pool or bad:
        raise AngieInputError(f"voices {bad or pool!r} must be 'espeak-ng:VOICE' or 'flite:VOICE' names")
    return pool


def check_tools() -> dict:
    """{"espeak-ng": path, "flite": path}, or one line telling how to install them."""
    paths = {t: shutil.which(t) for t in ("espeak-ng", "flite")}
    missing = [t for t, p in paths.items() if not p]
    if missing:
        raise AngieInputError(f"synth version 4 speaks its audio with espeak-ng and flite; "
                              f"{' and '.join(missing)} not installed: {INSTALL}")
    return paths


def warm_up() -> None:
    """Load the resampler once (about 1.5 s on first use) and librosa's numba kernels
    (core.audio.jit_ready), so that forked workers share them instead of each compiling."""
    from ..audio import jit_ready
    librosa = jit_ready()
    librosa.resample(np.zeros(441), orig_sr=22050, target_sr=16000, res_type="soxr_hq")


def speaker_habit(style: dict, speaker: int, pool: tuple) -> dict:
    """A speaker's voice habits: a base voice of the pool, and the centres of its rate
    (words per minute, from the style's syllable rate) and pitch (from its f0)."""
    v = style["voice"]
    return {"base": pool[int(speaker) % len(pool)],
            "wpm": 60.0 + 25.0 * float(v["syll_rate"]),
            "pitch": float(np.clip(30.0 + 0.25 * (float(v["f0"]) - 100.0), 15.0, 80.0)),
            "f0_factor": 1.0 + 0.002 * (float(v["f0"]) - 160.0),
            "pause": [float(x) for x in v["pause"]]}


def draw_voice(habit: dict, pool: tuple, rng: np.random.Generator, name: str | None = None) -> dict:
    """The voice of one clip: the base voice (P_BASE_VOICE) or another of the pool, at a
    rate and pitch around the speaker's."""
    others = [p for p in pool if p != habit["base"]]
    pick = habit["base"] if (rng.random() < P_BASE_VOICE or not others) else others[int(rng.integers(len(others)))]
    name = name or pick
    wpm = int(round(habit["wpm"] * rng.uniform(0.85, 1.10)))
    pitch = int(round(np.clip(habit["pitch"] + rng.uniform(-10.0, 10.0), 0, 99)))
    f0 = habit["f0_factor"] * float(rng.uniform(0.92, 1.08))
    engine, v = name.split(":", 1)
    out = {"name": name, "engine": engine, "voice": v, "language": voice_language(name),
           "split": voice_split(name), "wpm": wpm}
    if engine == "espeak-ng":
        out["pitch"] = pitch
    else:
        out["duration_stretch"] = round(175.0 / wpm, 4)
        out["f0_mean"] = round(FLITE_F0.get(v, 120.0) * f0, 2)
    return out


def _tts(voice: dict, text: str, path: str, tools: dict) -> None:
    if voice["engine"] == "espeak-ng":
        cmd = [tools["espeak-ng"], "-v", voice["voice"], "-s", str(voice["wpm"]), "-p", str(voice["pitch"]),
               "-w", path, text]
    else:
        cmd = [tools["flite"], "-voice", voice["voice"], "--setf", f"duration_stretch={voice['duration_stretch']}",
               "--setf", f"int_f0_target_mean={voice['f0_mean']}", "-t", text, "-o", path]
    try:
        r = subprocess.run(cmd, capture_output=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise AngieInputError(f"{voice['engine']} failed for voice '{voice['voice']}': {e}") from None
    if r.returncode != 0 or not os.path.exists(path) or os.path.getsize(path) <= 44:
        msg = (r.stderr or r.stdout or b"").decode("utf-8", "replace").strip().splitlines()
        raise AngieInputError(f"{voice['engine']} failed for voice '{voice['voice']}' (exit {r.returncode})"
                              f"{': ' + msg[0] if msg else ''}; check it with {voice['engine']} --help")


def _frame_db(x: np.ndarray, hop: int) -> np.ndarray:
    n = len(x) // hop
    f = x[:n * hop].astype(np.float64).reshape(n, hop)
    return 10.0 * np.log10(np.mean(f * f, 1) + 1e-12)


def _trim(x: np.ndarray, sr: int) -> np.ndarray:
    """The sentence without its leading and trailing silence (10 ms frames 40 dB below
    its loudest), 10 ms kept each side: the pauses between sentences are then ours."""
    hop = sr // 100
    db = _frame_db(x, hop)
    on = np.flatnonzero(db > db.max() - 40.0)
    if on.size == 0:
        return x[:0]
    return x[max(0, (on[0] - 1) * hop):min(len(x), (on[-1] + 2) * hop)]


SPEECH_RMS = 0.07           # each sentence's level in speech (about -23 dBFS) before augmentation


def speak(habit: dict, pool: tuple, seconds: float, sr: int, rng: np.random.Generator,
          voice_name: str | None = None) -> dict:
    """Clean speech of exactly round(seconds * sr) samples: a lead-in pause, then
    sentences of the clip's voice separated by pauses drawn from the speaker's pause
    range, until the clip is filled (the last sentence may be cut).  Returns {"audio",
    "voice", "sentences", "pauses" (the inserted silences, s), "spans" (the sentences, s)}."""
    from ..audio import load_audio
    tools = check_tools()
    voice = draw_voice(habit, pool, rng, voice_name)
    texts = SENTENCES[voice["language"]]
    order = rng.permutation(len(texts))
    n = int(round(seconds * sr))
    out = np.zeros(n, np.float32)
    lead = min(float(rng.uniform(0.2, 0.6)), max(0.0, seconds - 0.8))     # short clips speak too
    pauses, spans, said = [[0.0, lead]], [], []
    cur = int(round(lead * sr))
    pa_lo, pa_hi = habit["pause"]
    k = 0
    with tempfile.TemporaryDirectory(prefix="angie-synth-") as tmp:
        path = os.path.join(tmp, "s.wav")
        while cur < n - int(0.6 * sr):          # a sentence gets at least 0.6 s
            text = texts[int(order[k % len(order)])]
            k += 1
            _tts(voice, text, path, tools)
            w = _trim(load_audio(path, sr), sr).astype(np.float64)
            if w.size == 0:
                if k > 2 * len(texts):
                    raise AngieInputError(f"{voice['engine']} voice '{voice['voice']}' speaks only silence")
                continue
            hop = sr // 100
            db = _frame_db(w, hop)
            loud = db > db.max() - 30.0
            rms = np.sqrt(np.mean(w[:len(db) * hop].reshape(-1, hop)[loud] ** 2))
            # each sentence has its own loudness, as version 3 gave each phrase its own
            w *= SPEECH_RMS * float(rng.uniform(0.6, 1.0)) / max(rms, 1e-9)
            w *= min(1.0, 0.95 / max(np.abs(w).max(), 1e-9))
            m = min(len(w), n - cur)
            out[cur:cur + m] = w[:m]
            spans.append([cur / sr, (cur + m) / sr])
            said.append(text)
            cur += m
            gap = int(round(float(rng.uniform(pa_lo, pa_hi)) * sr))
            pauses.append([cur / sr, min(cur + gap, n) / sr])
            cur += gap
    if pauses[-1][1] < n / sr:          # the silence left at the end
        pauses[-1][1] = n / sr
    pauses = [[round(a, 5), round(b, 5)] for a, b in pauses if b > a]
    return {"audio": out, "voice": voice, "sentences": said, "pauses": pauses,
            "spans": [[round(a, 5), round(b, 5)] for a, b in spans]}


# --------------------------------------------------------------------- augmentation

def _shelf_db(f: np.ndarray, kind: str, gain_db: float, fc: float) -> np.ndarray:
    r = (f / fc) ** 2
    if kind == "low_shelf":
        return gain_db / (1.0 + r)
    if kind == "high_shelf":
        return gain_db * r / (1.0 + r)
    # tilt: gain_db per three octaves about fc, limited to +-gain_db
    return np.clip(gain_db * np.log2(np.maximum(f, 1.0) / fc) / 3.0, -abs(gain_db), abs(gain_db))


def augment(x: np.ndarray, sr: int, rng: np.random.Generator, speech_mask: np.ndarray | None = None):
    """(augmented float32 audio of the same length, what was done).  In order: an
    equalisation, a room (reverb), for some clips a sample-rate round trip, a level and
    additive noise at an SNR measured on the speech (`speech_mask`, per sample)."""
    y = np.asarray(x, np.float64).copy()
    n = len(y)
    info = {}
    nf = 1 << int(np.ceil(np.log2(max(n, 2))))
    # equalisation: a gentle shelf or tilt, zero phase
    kind = ("low_shelf", "high_shelf", "tilt")[int(rng.integers(3))]
    eq_gain = float(rng.uniform(-6.0, 6.0))
    fc = float(np.exp(rng.uniform(np.log(250.0), np.log(4000.0))))
    f = np.fft.rfftfreq(nf, 1.0 / sr)
    y = np.fft.irfft(np.fft.rfft(y, nf) * 10.0 ** (_shelf_db(f, kind, eq_gain, fc) / 20.0), nf)[:n]
    info["eq"] = {"kind": kind, "gain_db": round(eq_gain, 3), "freq_hz": round(fc, 1)}
    # a room: exponentially decaying noise (60 dB over rt60), mixed with the dry sound
    rt60 = float(rng.uniform(0.1, 0.6))
    wet = float(rng.uniform(0.1, 0.5))
    L = int(rt60 * sr)
    u = np.arange(L) / sr
    ir = rng.standard_normal(L) * np.exp(-6.9078 * u / rt60)
    ir[:int(0.002 * sr)] *= np.linspace(0.0, 1.0, int(0.002 * sr))      # no click at the start
    ir /= np.sqrt(np.sum(ir ** 2))
    m = 1 << int(np.ceil(np.log2(n + L)))
    rev = np.fft.irfft(np.fft.rfft(y, m) * np.fft.rfft(ir, m), m)[:n]
    y = (1.0 - wet) * y + wet * rev
    info["reverb"] = {"rt60_s": round(rt60, 4), "wet": round(wet, 4)}
    # a sample-rate round trip (a narrowband channel) for some clips
    if rng.random() < 0.4:
        import librosa
        low = int(rng.choice([8000, 11025, 12000]))
        z = librosa.resample(librosa.resample(y, orig_sr=sr, target_sr=low, res_type="soxr_hq"),
                             orig_sr=low, target_sr=sr, res_type="soxr_hq")
        y = np.pad(z[:n], (0, max(0, n - len(z))))
        info["resample_hz"] = low
    else:
        info["resample_hz"] = None
    gain_db = float(rng.uniform(-12.0, 0.0))
    y *= 10.0 ** (gain_db / 20.0)
    info["gain_db"] = round(gain_db, 3)
    # noise: white to pink (0 .. -3 dB per octave), at an SNR over the speech samples
    snr = float(rng.uniform(20.0, 50.0))
    tilt = float(rng.uniform(-3.0, 0.0))
    noise = np.fft.irfft(np.fft.rfft(rng.standard_normal(nf))
                         * (np.maximum(f, 20.0) / 1000.0) ** (tilt / 6.0206), nf)[:n]
    sel = speech_mask if speech_mask is not None and speech_mask.any() else np.ones(n, bool)
    p_speech = float(np.mean(y[sel] ** 2))
    noise *= np.sqrt(p_speech / 10.0 ** (snr / 10.0) / max(float(np.mean(noise ** 2)), 1e-20))
    y += noise
    info["noise"] = {"snr_db": round(snr, 3), "tilt_db_per_octave": round(tilt, 3)}
    return np.clip(y, -0.99, 0.99).astype(np.float32), info


# ------------------------------------------------------------------------ timeline

HOP_S = 0.01
WIN_S = 0.025
SILENCE_DB = -30.0          # a frame this far below the clip's loud frames (95th percentile) is quiet
FLOOR_DB = -70.0            # and any frame below -70 dBFS (digital silence has no loud frames)
PAUSE_MIN_S = 0.25          # a quiet run at least this long is a pause (a phrase break)
PHRASE_MIN_S = 0.08         # shorter sound between pauses (a click, a breath) is no phrase
NUCLEUS_DIST_S = 0.12       # syllable nuclei are at least this far apart
NUCLEUS_FLOOR_DB = -25.0    # and within this of the band envelope's loud frames
NUCLEUS_PROM_DB = 1.5       # and rise this far above the dips to their sides
SMOOTH_S = 0.015         # the band envelope is smoothed by a Gaussian of this sigma
STRESS_FRACTION = 1.0 / 3.0


def _intervals(mask: np.ndarray) -> list:
    """[start, end) index runs where mask is true."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _envelopes(x: np.ndarray, sr: int):
    """Per 10 ms frame (centred on k * HOP_S): broadband level (dB) and the power of the
    300-3000 Hz band, smoothed."""
    hop, win = int(round(HOP_S * sr)), int(round(WIN_S * sr))
    n_fft = 1 << int(np.ceil(np.log2(win)))
    T = int(np.ceil(len(x) / hop))
    xp = np.pad(np.asarray(x, np.float64), (win // 2, win + T * hop - len(x)))
    idx = np.arange(T)[:, None] * hop + np.arange(win)[None, :]
    fr = xp[idx] * np.hanning(win)[None, :]
    level = 10.0 * np.log10(np.mean(fr ** 2, 1) / 0.375 + 1e-12)
    P = np.abs(np.fft.rfft(fr, n_fft, axis=1)) ** 2
    f = np.fft.rfftfreq(n_fft, 1.0 / sr)
    band = P[:, (f >= 300.0) & (f <= 3000.0)].sum(1)
    s = SMOOTH_S / HOP_S
    k = np.arange(-int(4 * s), int(4 * s) + 1)
    g = np.exp(-0.5 * (k / s) ** 2)
    band = np.convolve(band, g / g.sum(), mode="same")
    return level, band


def _peaks(e: np.ndarray, floor: float, prom: float, dist: int) -> list:
    """Indices of the local maxima of e above `floor` that rise `prom` over the lowest
    point between them and the nearest higher sample on each side, at least `dist` apart
    (the higher kept first)."""
    n = len(e)
    cand = [k for k in range(n) if e[k] > floor and (k == 0 or e[k] > e[k - 1])
            and (k == n - 1 or e[k] >= e[k + 1])]
    keep = []
    for k in cand:
        lo = k
        while lo > 0 and e[lo - 1] <= e[k]:
            lo -= 1
        hi = k
        while hi < n - 1 and e[hi + 1] <= e[k]:
            hi += 1
        base = max(e[lo:k + 1].min(), e[k:hi + 1].min())
        if e[k] - base >= prom:
            keep.append(k)
    out = []
    for k in sorted(keep, key=lambda k: -e[k]):
        if all(abs(k - j) >= dist for j in out):
            out.append(k)
    return sorted(out)


def detect_timeline(x: np.ndarray, sr: int, known_pauses=None):
    """The timeline the motion code reads (see synth._timeline) detected from speech x,
    and the articulation envelope (per sample) that opens the mouth.

    Pauses: runs of frames SILENCE_DB below the loud frames lasting PAUSE_MIN_S, joined
    with `known_pauses` (the silences put between the sentences); phrases are the sound
    between them.  Syllables: peaks of the smoothed 300-3000 Hz band envelope (dB) in a
    phrase; a syllable's onset is where the envelope (amplitude) has risen half way from
    the dip before the peak to the peak.  Stress: in each phrase about STRESS_FRACTION of
    the syllables, the most prominent (the band energy from the onset to the next
    onset: loudness x length), no two adjacent.  amp: the nucleus' amplitude over the
    clip's 90th percentile, halved for unstressed syllables (version 3's scale)."""
    x = np.asarray(x, np.float64)
    seconds = len(x) / sr
    level, band = _envelopes(x, sr)
    T = len(level)
    t = np.arange(T) * HOP_S
    quiet = (level < np.percentile(level, 95) + SILENCE_DB) | (level < FLOOR_DB)
    pause = np.zeros(T, bool)
    need = int(round(PAUSE_MIN_S / HOP_S))
    for a, b in _intervals(quiet):
        if b - a >= need or a == 0 or b == T:
            pause[a:b] = True
    for a, b in known_pauses or ():
        pause[(t >= a) & (t < b)] = True
    speech = ~pause
    for a, b in _intervals(speech):
        if (b - a) * HOP_S < PHRASE_MIN_S:
            speech[a:b] = False
    runs = _intervals(speech)
    phrases = [[float(t[a]), float(min(t[b - 1] + HOP_S, seconds))] for a, b in runs]
    edb = 10.0 * np.log10(band + 1e-12)
    floor = np.percentile(edb[speech], 95) + NUCLEUS_FLOOR_DB if speech.any() else np.inf
    amp_env = np.sqrt(band)
    nuclei = []                 # (phrase index, onset s, peak frame, score)
    for p, (a, b) in enumerate(runs):
        seg = edb[a:b]
        pk = _peaks(seg, floor, NUCLEUS_PROM_DB, int(round(NUCLEUS_DIST_S / HOP_S)))
        prev = 0
        ons = []
        for k in pk:
            lo = prev + int(np.argmin(seg[prev:k + 1]))     # the dip before the peak
            env = amp_env[a + lo:a + k + 1]
            half = env[0] + 0.5 * (env[-1] - env[0])
            j = int(np.argmax(env >= half))
            if j > 0:           # interpolate the crossing between frames
                j0 = j - 1 + (half - env[j - 1]) / max(env[j] - env[j - 1], 1e-20)
            else:
                j0 = 0.0
            ons.append((a + lo + j0) * HOP_S)
            prev = k
        for i, k in enumerate(pk):
            end = ons[i + 1] if i + 1 < len(pk) else phrases[p][1]
            f0, f1 = int(round(ons[i] / HOP_S)), max(int(round(end / HOP_S)), int(round(ons[i] / HOP_S)) + 1)
            nuclei.append([p, ons[i], a + k, float(band[f0:f1].sum()) * HOP_S, end - ons[i]])
    ref = float(np.percentile([amp_env[k] for _, _, k, _, _ in nuclei], 90)) if nuclei else 1.0
    stressed = set()
    for p in range(len(runs)):
        idx = [i for i, nu in enumerate(nuclei) if nu[0] == p]
        want = max(1, int(round(STRESS_FRACTION * len(idx)))) if idx else 0
        got = 0
        for i in sorted(idx, key=lambda i: -nuclei[i][3]):
            if got >= want:
                break
            if not ({i - 1, i + 1} & stressed & set(idx)):      # no two adjacent in a phrase
                stressed.add(i)
                got += 1
    syl = []
    for i, (_p, on, k, score, dur) in enumerate(nuclei):
        st = i in stressed
        r = float(np.clip(amp_env[k] / max(ref, 1e-12), 0.15, 1.2))
        syl.append({"onset": float(on), "dur": float(dur), "stressed": st,
                    "amp": r * (1.0 if st else 0.5), "peak": float(k * HOP_S), "score": score})
    pauses = []
    edges = [0.0] + [v for ph in phrases for v in ph] + [seconds]
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a > 1e-6:
            pauses.append([a, b])
    beats = [s for s in syl if s["stressed"]]
    tl = {"syllables": syl, "phrases": phrases, "pauses": pauses,
          "beats": [s["onset"] for s in beats], "beat_amps": [s["amp"] for s in beats]}
    # the mouth follows the band envelope (amplitude, 1 at the reference nucleus), shut in pauses
    art_f = np.clip(amp_env / max(ref, 1e-12) - 0.03, 0.0, 1.2) * speech
    ts = np.arange(len(x)) / sr
    art = np.interp(ts, t, art_f)
    for a, b in pauses:
        art[(ts >= a) & (ts < b)] = 0.0
    return tl, art
