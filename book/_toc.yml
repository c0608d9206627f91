# Table of contents (Jupyter Book 1.x, sphinx-external-toc).
# Entries are file names without the suffix; chapters are NN_<topic>.md.
format: jb-book
root: intro
parts:
  - caption: Before you start
    chapters:
      - file: 00_how_to_use
      - file: notation
  - caption: "Part I: value-based deep RL"
    numbered: true
    chapters:
      - file: 01_dqn
      - file: 02_atari
      - file: 03_double
      - file: 04_dueling
      - file: 05_per
      - file: 06_noisy
      - file: 07_c51
      - file: 08_nstep
      - file: 09_rainbow
  - caption: "Part II: maximum entropy and actor-critic"
    numbered: true
    chapters:
      - file: 10_soft_pi
      - file: 11_sac
      - file: 12_temperature
      - file: 13_ddpg_td3
  - caption: "Part III: open questions"
    numbered: true
    chapters:
      - file: 14_open_questions
  - caption: Appendix
    chapters:
      - file: results
      - file: performance
      - file: references
