"""The voice loop: wake on "Doctor", transcribe offline (pocketsphinx), answer through the service, speak
back (espeak-ng). Everything here runs without a network; see docs/voice.md."""
